"""``tagavlm eval``: the command line of :mod:`harness_adapters.builtin.evaluate`.

    tagavlm eval --config eval_configs/baseline_shortest_val_unseen.yaml
    tagavlm eval --agent random --split val_unseen --data-dir $DATA --output runs/random
    tagavlm eval --dataset r4r --agent shortest --split val_unseen --data-dir $DATA
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from tagavlm_plugin.config_utils import load_config

from ..builtin.evaluate import EvalConfig, run_evaluation

FLAG_FIELDS = (("agent", "agent"), ("dataset", "dataset"), ("split", "split"), ("data_dir", "data_dir"),
               ("output", "output"))
"""``--flag`` → config field of the flags that set a field directly."""


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """File, then the explicit flags, then ``--set`` overrides (later wins)."""
    base: dict[str, Any] = {}
    for flag, key in FLAG_FIELDS:
        value = getattr(args, flag, None)
        if value is not None:
            base[key] = value
    if getattr(args, "no_progress", False):
        base["progress"] = False
    if getattr(args, "allow_non_walk_gt", False):
        base["allow_non_walk_gt"] = True
    return load_config(EvalConfig, args.config, list(args.set or []), base=base)


def _run_command(args: argparse.Namespace) -> int:
    run_evaluation(config_from_args(args))
    return 0


def add_eval_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm eval``."""
    from ..datasets import available_datasets

    parser = subparsers.add_parser(
        "eval", help="evaluate an agent on a split of R2R, R4R or REVERIE (built-in harness)",
        description="Run an agent on a split of a dataset in the built-in harness, resumably.",
        epilog="Config fields: " + ", ".join(f.name for f in dataclasses.fields(EvalConfig)),
    )
    parser.add_argument("--config", type=Path, help="YAML file mapped onto EvalConfig")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config field (repeatable), e.g. --set batch_size=16")
    parser.add_argument("--agent", help="agent name (overrides the config)")
    parser.add_argument("--dataset", help=f"dataset: {', '.join(available_datasets())} (default r2r)")
    parser.add_argument("--split", help="split name, e.g. val_unseen")
    parser.add_argument("--data-dir", dest="data_dir",
                        help="folder with the dataset's folder (r2r/, r4r/, reverie/) and connectivity/")
    parser.add_argument("--output", help="output folder (reuse it to resume)")
    parser.add_argument("--no-progress", dest="no_progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--allow-non-walk-gt", dest="allow_non_walk_gt", action="store_true",
                        help="score ground-truth paths that are not walks on the navigation graph")
    parser.set_defaults(func=_run_command)
    return parser
