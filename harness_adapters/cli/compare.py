"""The ``tagavlm compare`` subcommand (registered by ``harness_adapters.cli``).

    tagavlm compare runs/random runs/shortest DUET/preds/detail_val_unseen.json MapGPT/preds \\
        --name random --name shortest --name duet --name mapgpt --reference random \\
        --data-dir $DATA --output runs/compare

    tagavlm compare runs/reverie_random runs/reverie_shortest DUET/preds/submit_val_unseen.json \
        --dataset reverie --data-dir $DATA

Prints one table per dataset and split (R2R / R4R: TL, NE, OSR, SR, SPL, nDTW, SDTW, CLS; REVERIE:
TL, OSR, SR, SPL, RGS, RGSPL; then episodes) and, against the reference, the SR / SPL (REVERIE: and
RGS) differences with paired bootstrap 95% intervals over paths and McNemar's test; with
``--output`` also writes compare.json, compare.md and compare.png there
(:mod:`harness_adapters.analysis.compare`). ``--dataset`` (default R2R) is the dataset of inputs that
do not record one; a run folder's ``run.json`` says its own, and one that differs from an explicit
``--dataset`` is refused.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from tagavlm_plugin.config_utils import ConfigError


def add_compare_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm compare``; the parser's ``func`` runs it and returns the exit code."""
    from harness_adapters.analysis.compare import DEFAULT_RESAMPLES, DEFAULT_SEED

    parser = subparsers.add_parser(
        "compare",
        help="agents' results side by side, with paired bootstrap intervals and McNemar's test",
        description="Compare runs of tagavlm eval, DUET predictions (submit_/detail_{split}.json), MapGPT saved "
                    "predictions (case_InstrID_*.json) and R2R / R4R / REVERIE leaderboard submissions on the "
                    "same episodes.",
    )
    parser.add_argument("inputs", nargs="+", type=Path, metavar="RUN_OR_FILE",
                        help="a run folder / results.jsonl, a DUET or submission JSON, a MapGPT preds folder or file")
    parser.add_argument("--name", action="append", default=None, dest="names",
                        help="display name of the input at the same position (repeatable; default: the run's "
                             "agent or the file name)")
    parser.add_argument("--reference", default=None, help="agent the others are compared with (default: the first)")
    parser.add_argument("--split", default=None,
                        help="split of inputs that do not record it (MapGPT predictions, submissions not named "
                             "submit_{split}.json)")
    parser.add_argument("--dataset", default=None, metavar="NAME",
                        help="r2r, r4r or reverie: the dataset of inputs that do not record one (default: r2r; "
                             "a run folder's run.json names its own)")
    parser.add_argument("--data-dir", type=Path, default=None, dest="data_dir",
                        help="folder with the dataset's annotations (r2r/, r4r/ or reverie/) and connectivity/ "
                             "(needed to score anything but our runs)")
    parser.add_argument("--output", type=Path, default=None, help="folder for compare.json, compare.md, compare.png")
    parser.add_argument("--intersect", action="store_true",
                        help="compare on the episodes every agent has instead of refusing different episode sets")
    parser.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES,
                        help=f"bootstrap resamples (default: {DEFAULT_RESAMPLES})")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"bootstrap seed (default: {DEFAULT_SEED})")
    parser.set_defaults(func=run_compare_command)
    return parser


def run_compare_command(args: argparse.Namespace) -> int:
    from harness_adapters.analysis.compare import (
        Scorer,
        check_resamples,
        compare,
        load_results,
        to_markdown,
        write_outputs,
    )

    names = args.names or []
    if len(names) > len(args.inputs):
        raise ConfigError(f"--name given {len(names)} times for {len(args.inputs)} inputs")
    try:
        check_resamples(args.resamples)
    except ValueError as exc:
        raise ConfigError(f"--{exc}") from None
    scorer = Scorer(args.data_dir, args.dataset)
    agents = [load_results(path, args.split, name=names[i] if i < len(names) else None, scorer=scorer)
              for i, path in enumerate(args.inputs)]
    results = compare(agents, args.reference, args.intersect, args.resamples, args.seed)
    print(to_markdown(results), end="")
    if args.output is not None:
        paths = write_outputs(results, args.output, agents, args.resamples, args.seed)
        print(f"\nwrote {', '.join(str(p) for p in paths.values())}")
    return 0
