"""The ``tagavlm demo`` subcommand (registered by ``harness_adapters.cli``).

    tagavlm demo [--config eval_configs/demo.yaml] [--set key=value ...] [--cache DIR] [--output DIR] [--retrain]

Runs the embedded end-to-end demo: synthetic world → SAP samples → tiny TagaVLM training →
evaluation next to the baselines → report folder (:mod:`harness_adapters.demo.pipeline`). Bad input
raises a ``ConfigError``: ``harness_adapters.cli.main`` prints it as one ``tagavlm demo: error: ...``
line with exit 2.
"""
from __future__ import annotations

import argparse
from pathlib import Path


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
    from harness_adapters.demo.pipeline import load_demo_config, run_demo, weights_build, weights_build_line

    config = load_demo_config(args.config, args.overrides, cache_dir=args.cache, output_dir=args.output)
    result = run_demo(config, retrain=args.retrain)
    print()
    print(result.table_markdown)
    print()
    print(weights_build_line(weights_build(config)))
    print(f"report: {result.report.html}")
    return 0
