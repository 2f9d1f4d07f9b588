"""The ``tagavlm`` console script: one argparse subcommand per module.

Each entry of :data:`SUBCOMMANDS` names a ``module:function`` that adds a subparser and sets
``func`` (``func(args) -> int``). Modules keep heavy imports (torch, transformers) inside the
command's function, so ``tagavlm --help`` and ``tagavlm eval`` with a baseline stay fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from tagavlm_plugin.config_utils import ConfigError

SUBCOMMANDS = (
    "harness_adapters.builtin.evaluate:add_parser",  # eval
    "harness_adapters.cli.list_adapters:add_list_adapters_command",  # list-adapters
    "harness_adapters.cli.convert:add_convert_command",  # convert
    "harness_adapters.cli.demo:add_demo_command",  # demo
    "harness_adapters.cli.demo:add_plot_command",  # plot
    "harness_adapters.cli.demo:add_decisions_command",  # decisions
    "harness_adapters.cli.demo:add_outcomes_command",  # outcomes
    "harness_adapters.cli.compare:add_compare_command",  # compare
    "harness_adapters.cli.train:add_build_sap_command",  # build-sap
    "harness_adapters.cli.train:add_train_command",  # train
)
EXIT_USAGE = 2
"""Exit status for a bad config, flag or file (argparse's convention)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tagavlm", description="TagaVLM for vision-language navigation (R2R).")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for spec in SUBCOMMANDS:
        module_name, attr = spec.split(":")
        getattr(importlib.import_module(module_name), attr)(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tagavlm``; config and data errors print one line and exit with 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        print(f"tagavlm {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE

