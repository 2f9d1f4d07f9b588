"""The ``tagavlm plot`` subcommand (registered by ``harness_adapters.cli``).

    tagavlm plot --results RUN/results.jsonl --data-dir DIR --output OUT [--episodes N|all] [--split S]
                 [--dataset r2r|r4r|reverie]

Draws the top-down episode maps of any results file written by the built-in harness, real R2R,
R4R and REVERIE included (:mod:`harness_adapters.analysis.plotting`); on REVERIE the viewpoints that
see the target object are drawn as goals. The dataset and split default to the run's ``run.json``
(no ``dataset`` there: R2R). Long loops show a progress bar on stderr when it is a terminal
(``--no-progress`` hides it).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from harness_adapters.cli.common import missing_field
from tagavlm_plugin.config_utils import check_output_folder

DEFAULT_PLOT_EPISODES = 5
"""``tagavlm plot`` draws this many maps unless told otherwise: one takes about a second (50 took 47 s)."""
ALL_EPISODES = "all"


def _episode_count(text: str) -> int | None:
    """``--episodes``: a positive count, or ``all`` (None: every episode)."""
    if text.strip().lower() == ALL_EPISODES:
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 1 or '{ALL_EPISODES}', got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1 or '{ALL_EPISODES}', got {value}")
    return value


def add_plot_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm plot``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "plot",
        help="top-down episode maps for a results file of the built-in harness",
        description="Draw one PNG per episode: navigation graph, ground truth, the agent's path with "
                    "backtracking marked, start, goal and where the agent stopped.",
    )
    parser.add_argument("--results", required=True, type=Path, help="per-episode results (JSON lines)")
    parser.add_argument("--data-dir", required=True, type=Path,
                        help="folder with the dataset's annotations (r2r/, r4r/ or reverie/) and connectivity/")
    parser.add_argument("--output", required=True, type=Path, help="folder for the PNG files")
    parser.add_argument("--episodes", type=_episode_count, default=DEFAULT_PLOT_EPISODES, metavar="N|all",
                        help=f"plot the first N episodes, or '{ALL_EPISODES}' (default: {DEFAULT_PLOT_EPISODES})")
    parser.add_argument("--split", default=None,
                        help="annotation split of the episodes (default: R2R searches every R2R_*.json; "
                             "other datasets take the run.json's split, else every split)")
    parser.add_argument("--dataset", default=None, metavar="NAME",
                        help="r2r, r4r or reverie (default: the run.json's dataset, else r2r)")
    parser.add_argument("--instr-id", action="append", default=None, dest="instr_ids",
                        help="plot this episode (repeatable); overrides --episodes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_plot_command)
    return parser


def run_plot_command(args: argparse.Namespace) -> int:
    from harness_adapters.analysis.plotting import plot_results

    check_output_folder(args.output, "--output")
    try:
        written = plot_results(args.results, args.data_dir, args.output, episodes=args.episodes,
                               split=args.split, instr_ids=args.instr_ids, progress=not args.no_progress,
                               dataset=args.dataset)
    except KeyError as exc:
        raise missing_field(exc, args.results) from None
    capped = args.instr_ids is None and args.episodes is not None and len(written) == args.episodes
    hint = f" (the first {args.episodes}; --episodes {ALL_EPISODES} draws every episode)" if capped else ""
    print(f"wrote {len(written)} episode map(s) to {args.output}{hint}")
    return 0
