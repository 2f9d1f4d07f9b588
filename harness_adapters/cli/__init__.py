"""The ``tagavlm`` console script: one argparse subcommand per module.

Each entry of :data:`SUBCOMMANDS` names a ``module:function`` that adds a subparser and sets
``func`` (``func(args) -> int``); a subcommand is one module of this package (``render.py`` holds the
two rendering commands, ``eval`` lives in ``builtin/evaluate.py``). The only entry points are the
``tagavlm`` console script and ``python -m harness_adapters.cli`` (what launchers run); a command
raises its errors and :func:`main` is the single place that prints them. Modules keep heavy imports
(torch, transformers) inside the command's function, so ``tagavlm --help`` and ``tagavlm eval`` with a
baseline stay fast.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
from collections.abc import Sequence

from tagavlm_plugin.errors import is_user_error, user_message

SUBCOMMANDS = (
    "harness_adapters.cli.eval:add_eval_command",  # eval
    "harness_adapters.cli.list_adapters:add_list_adapters_command",  # list-adapters
    "harness_adapters.cli.convert:add_convert_command",  # convert
    "harness_adapters.cli.demo:add_demo_command",  # demo
    "harness_adapters.cli.plot:add_plot_command",  # plot
    "harness_adapters.cli.decisions:add_decisions_command",  # decisions
    "harness_adapters.cli.outcomes:add_outcomes_command",  # outcomes
    "harness_adapters.cli.compare:add_compare_command",  # compare
    "harness_adapters.cli.build_sap:add_build_sap_command",  # build-sap
    "harness_adapters.cli.train:add_train_command",  # train
    "harness_adapters.cli.render:add_render_views_command",  # render-views
    "harness_adapters.cli.render:add_downsize_skybox_command",  # downsize-skybox
    "harness_adapters.cli.make_r4r:add_make_r4r_command",  # make-r4r
)
EXIT_USAGE = 2
"""Exit status for a bad config, flag or file (argparse's convention)."""
EXIT_BUG = 1
"""Exit status for an unexpected exception (printed with its traceback: a bug to report)."""
EXIT_BROKEN_PIPE = 141
"""128 + SIGPIPE: what a shell reports for a tool whose reader (``| head``) went away."""
EXIT_INTERRUPTED = 130
"""128 + SIGINT: Ctrl-C, reported without a traceback."""
BUG_REPORT_LINE = ("tagavlm {command}: internal error (a bug, not your input): please report it with the "
                   "command line and the traceback above")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tagavlm", description="TagaVLM for vision-language navigation (R2R).")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for spec in SUBCOMMANDS:
        module_name, attr = spec.split(":")
        getattr(importlib.import_module(module_name), attr)(subparsers)
    return parser


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush cannot raise again."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # an in-memory stream (tests): nothing to redirect
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tagavlm``.

    A user error (:func:`tagavlm_plugin.errors.is_user_error`: a bad config, flag or file) prints
    ``tagavlm <cmd>: error: ...`` and exits with 2; any other exception is a bug: its traceback and a
    line asking to report it, exit 1. A reader that closes stdout early (``| head``) ends the command
    quietly, like other command-line tools.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        print(f"tagavlm {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - the one place that decides user error vs. bug
        if is_user_error(exc):
            print(f"tagavlm {args.command}: error: {user_message(exc)}", file=sys.stderr)
            return EXIT_USAGE
        traceback.print_exc(file=sys.stderr)
        print(BUG_REPORT_LINE.format(command=args.command), file=sys.stderr)
        return EXIT_BUG

