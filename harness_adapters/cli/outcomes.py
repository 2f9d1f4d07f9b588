"""The ``tagavlm outcomes`` subcommand (registered by ``harness_adapters.cli``).

    tagavlm outcomes --results RUN/results.jsonl [--results ...] --data-dir DIR [--output F]
                     [--dataset r2r|r4r|reverie]

Where closed-loop episodes go wrong (:mod:`harness_adapters.analysis.outcomes`): one column per
results file; on REVERIE also the grounding rows. The dataset defaults to each run's ``run.json``
(no ``dataset`` there: R2R).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from harness_adapters.cli.common import missing_field, write_json_report
from tagavlm_plugin.config_utils import ConfigError, check_output_folder


def add_outcomes_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm outcomes``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "outcomes",
        help="where closed-loop episodes go wrong (first move, ground-truth moves followed, goal room reached)",
        description="Read results files of the built-in harness next to the ground truth and count how far each "
                    "agent followed the ground-truth path, how it stopped and, for the failures, whether it "
                    "reached the goal's room (synthetic worlds) or, on REVERIE, named the target object. One "
                    "column per results file.",
    )
    parser.add_argument("--results", required=True, type=Path, action="append", dest="results",
                        help="per-episode results (JSON lines); repeat to compare agents side by side")
    parser.add_argument("--name", action="append", default=None, dest="names",
                        help="column name per --results (default: the results file's folder name)")
    parser.add_argument("--data-dir", required=True, type=Path,
                        help="folder with the dataset's annotations (r2r/, r4r/ or reverie/) and connectivity/ "
                             "(a synthetic world adds the room rows)")
    parser.add_argument("--split", default=None,
                        help="annotation split of the episodes (default: R2R searches all; other datasets take "
                             "the run.json's split, else every split)")
    parser.add_argument("--dataset", default=None, metavar="NAME",
                        help="r2r, r4r or reverie (default: each run.json's dataset, else r2r)")
    parser.add_argument("--output", type=Path, default=None, help="also write the counts as JSON here")
    parser.set_defaults(func=run_outcomes_command)
    return parser


def run_outcomes_command(args: argparse.Namespace) -> int:
    from harness_adapters.analysis.outcomes import episode_outcomes, markdown

    names = args.names or [path.parent.name or str(path) for path in args.results]
    if len(names) != len(args.results):
        raise ConfigError(f"{len(names)} --name for {len(args.results)} --results")
    if args.output is not None:
        check_output_folder(args.output.parent, "--output")
    reports = []
    for name, path in zip(names, args.results):
        try:
            reports.append((name, episode_outcomes(path, args.data_dir, split=args.split, dataset=args.dataset)))
        except KeyError as exc:
            raise missing_field(exc, path) from None
    print(markdown(reports))
    if args.output is not None:
        write_json_report(args.output, {name: rep.to_json() for name, rep in reports})
    return 0
