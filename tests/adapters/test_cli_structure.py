"""The ``tagavlm`` CLI's layout: one module per subcommand that registers it, one entry point, one
error handler (every command's errors, ``train``'s included, are ``tagavlm <cmd>: error: ...``, exit 2)."""
from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

from harness_adapters import cli
from tests.reliability.fuzzing import run_cli

REPO = Path(__file__).resolve().parents[2]
COMMANDS = ("eval", "list-adapters", "convert", "demo", "plot", "decisions", "outcomes", "compare", "build-sap",
            "train", "render-views", "downsize-skybox", "make-r4r")
"""What ``tagavlm --help`` listed before the CLI was split into modules (the same commands, same order)."""
SHARED_MODULES = {"harness_adapters.cli.render": {"render-views", "downsize-skybox"}}
"""Modules that register more than one command (the two rendering commands share their helpers)."""
EVAL_MODULES = ("harness_adapters.builtin.evaluate", "harness_adapters.cli.eval")


def _registered(spec: str) -> set[str]:
    """The commands one ``module:function`` of :data:`cli.SUBCOMMANDS` adds to an empty parser."""
    module_name, attr = spec.split(":")
    subparsers = argparse.ArgumentParser().add_subparsers()
    getattr(importlib.import_module(module_name), attr)(subparsers)
    return set(subparsers.choices)


def test_help_lists_the_same_commands_in_the_same_order():
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert tuple(action.choices) == COMMANDS
    for name, sub in action.choices.items():
        assert callable(sub.get_default("func")), name


def test_each_subcommand_module_registers_its_command():
    seen: dict[str, set[str]] = {}
    for spec in cli.SUBCOMMANDS:
        module_name = spec.split(":")[0]
        seen.setdefault(module_name, set()).update(_registered(spec))
    for module_name, commands in seen.items():
        if module_name in SHARED_MODULES:
            assert commands == SHARED_MODULES[module_name]
        elif commands == {"eval"}:
            assert module_name in EVAL_MODULES
        else:
            # harness_adapters/cli/<command with '-' as '_'>.py registers exactly <command>
            assert module_name.startswith("harness_adapters.cli."), module_name
            assert commands == {module_name.rsplit(".", 1)[1].replace("_", "-")}, module_name
    assert sorted(c for cs in seen.values() for c in cs) == sorted(COMMANDS)


def test_no_second_entry_point():
    """``python -m harness_adapters.cli`` is ``tagavlm``; no subcommand module is a program of its own."""
    for path in sorted((REPO / "harness_adapters" / "cli").glob("*.py")):
        if path.name in ("__init__.py", "__main__.py"):
            continue
        source = path.read_text(encoding="utf-8")
        assert "__main__" not in source and not re.search(r"^def main\(", source, re.M), path.name
    uses = []
    for folder in ("README.md", "Makefile", "docs", "eval_configs", "benchmarks", "tests", "harness_adapters",
                   "tagavlm_plugin"):
        root = REPO / folder
        files = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file() and p.suffix in
                                                 (".md", ".py", ".yaml", ".yml", ".toml", ".cfg", "")]
        for path in files:
            if path == Path(__file__).resolve():
                continue
            text = path.read_text(encoding="utf-8", errors="replace")
            if re.search(r"-m\s+harness_adapters\.cli\.train\b|cli\.train import main\b", text):
                uses.append(str(path.relative_to(REPO)))
    assert uses == []


@pytest.mark.parametrize("argv, message", [
    (["train", "--config", "no/such/train.yaml"], "tagavlm train: error: "),
    (["train", "--config", "eval_configs/train_stage2_r2r.yaml", "--set", "optim.lrr=1"],
     "tagavlm train: error: "),
    (["compare", "no/such/run"], "tagavlm compare: error: no/such/run: not found"),
    (["plot", "--results", "no/such.jsonl", "--data-dir", ".", "--output", "{tmp}/maps"],
     "tagavlm plot: error: results file not found: no/such.jsonl"),
    (["outcomes", "--results", "no/such.jsonl", "--data-dir", "."],
     "tagavlm outcomes: error: results file not found: no/such.jsonl"),
    (["decisions", "--checkpoint", "no/such", "--data-dir", "."], "tagavlm decisions: error: no checkpoint"),
    (["build-sap", "--data-dir", ".", "--output", "{tmp}/sap", "--aug", "a.json"],
     "tagavlm build-sap: error: 1 --aug file(s) but 0 --aug-connectivity folder(s)"),
    (["build-sap", "--data-dir", "{tmp}", "--dataset", "nope", "--output", "{tmp}/sap"],
     "tagavlm build-sap: error: "),
])
def test_errors_go_through_the_single_handler(argv, message, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    run = run_cli([a.format(tmp=tmp_path) for a in argv])
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith(message) and run.stderr.count("\n") == 1, run.stderr
    assert "Traceback" not in run.stderr


def test_train_refusals_are_raised_not_printed(tmp_path, monkeypatch):
    """A ``checkpoint.output_dir`` refusal (printed without "error:" when train printed its own errors)
    comes out of the single handler like every other error; nothing in cli/train.py prints to stderr."""
    monkeypatch.chdir(REPO)
    afile = tmp_path / "afile"
    afile.write_text("x")
    run = run_cli(["train", "--config", "eval_configs/train_stage2_r2r.yaml", "--set", "validation.every_steps=0",
                   "--set", f"checkpoint.output_dir={afile}"])
    assert run.returncode == 2
    assert run.stderr.startswith("tagavlm train: error: checkpoint.output_dir: ") and run.stderr.count("\n") == 1
    for module in ("train.py", "build_sap.py"):
        assert "sys.stderr" not in (REPO / "harness_adapters" / "cli" / module).read_text(encoding="utf-8")
