"""The ``tagavlm demo`` and ``tagavlm plot`` subcommands (registered by ``harness_adapters.cli``).

    tagavlm demo [--config eval_configs/demo.yaml] [--set key=value ...] [--cache DIR] [--output DIR] [--retrain]
    tagavlm plot --results RUN/results.jsonl --data-dir DIR --output OUT [--episodes N] [--split S]

``demo`` runs the embedded end-to-end demo (synthetic world → SAP samples → tiny TagaVLM training
→ evaluation next to the baselines → report folder); ``plot`` draws the top-down episode maps
of any results file written by the built-in harness, real R2R included.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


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
                        help="folder with r2r/ (annotations, for the ground truth) and connectivity/")
    parser.add_argument("--output", required=True, type=Path, help="folder for the PNG files")
    parser.add_argument("--episodes", type=int, default=None, help="plot the first N episodes (default: all)")
    parser.add_argument("--split", default=None,
                        help="annotation split of the episodes (default: search every R2R_*.json)")
    parser.add_argument("--instr-id", action="append", default=None, dest="instr_ids",
                        help="plot this episode (repeatable); overrides --episodes")
    parser.set_defaults(func=run_plot_command)
    return parser


def run_plot_command(args: argparse.Namespace) -> int:
    from harness_adapters.plotting import plot_results

    if args.episodes is not None and args.episodes < 1:
        print(f"tagavlm plot: --episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    try:
        written = plot_results(args.results, args.data_dir, args.output, episodes=args.episodes,
                               split=args.split, instr_ids=args.instr_ids)
    except (FileNotFoundError, KeyError, ValueError, ImportError) as exc:
        print(f"tagavlm plot: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(written)} episode map(s) to {args.output}")
    return 0


def add_demo_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm demo``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "demo",
        help="embedded end-to-end demo on a synthetic house world (what `make demo` runs)",
        description="Generate the synthetic world, build SAP samples, train the tiny TagaVLM and its "
                    "no-STAR ablation, evaluate them next to the random/stop/shortest baselines on "
                    "synthetic val_unseen, print one table and write a report folder. Everything is "
                    "cached (keyed on the config hash), so a second run only evaluates.",
    )
    parser.add_argument("--config", type=Path, default=None,
                        help="demo YAML (default: the built-in preset, the same values as eval_configs/demo.yaml)")
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                        help="override a config field, e.g. --set train.max_steps=50 (repeatable)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache folder for the world, samples and checkpoints "
                             "(default: $TAGAVLM_CACHE or .cache/demo)")
    parser.add_argument("--output", type=Path, default=None,
                        help="output folder: evaluation runs in runs/, the report in report/ (default: runs/demo)")
    parser.add_argument("--retrain", action="store_true", help="ignore cached checkpoints and train again")
    parser.set_defaults(func=run_demo_command)
    return parser


def run_demo_command(args: argparse.Namespace) -> int:
    from harness_adapters.demo import load_demo_config, run_demo

    config = load_demo_config(args.config, args.overrides, cache_dir=args.cache, output_dir=args.output)
    result = run_demo(config, retrain=args.retrain)
    print()
    print(result.table_markdown)
    print()
    print(f"report: {result.report.html}")
    return 0
