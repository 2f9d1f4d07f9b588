"""Every command line in the README's code blocks parses, and every file it reads exists or is marked.

A command is a code-block line that runs ``tagavlm ...``, ``python -m harness_adapters.cli ...`` or
that module under ``accelerate launch`` / ``torchrun``. Each one is run through the real argument
parser (:func:`harness_adapters.cli.build_parser`), so an unknown subcommand or flag fails here;
``eval`` / ``train`` / ``demo`` commands are then loaded into their config dataclasses with their
``--config`` file and ``--set`` overrides, so a renamed field fails too, and a ``train`` command whose
config validates periodically must say where the data is (``--data-dir``). A path the command reads
(``--config``, ``--data-dir``, ``--checkpoint``, convert's source, a ``--set`` checkpoint or image
folder, ...) must be one of:

* a file shipped in the repository (it must exist);
* a placeholder the user fills in: ``$NAME`` (assigned in an earlier code-block line ``NAME=...``,
  or named in the README's prose) or anything under ``/path/to/``;
* something an earlier README command writes (its ``--output``, convert's destination, a training
  run's ``checkpoint.output_dir``, or a path named by an earlier non-``tagavlm`` line such as the
  synthetic-world generator or the ``save_pretrained`` snippet).

A path that only the loaded config names (a shipped config's checkpoint or image folder) may also be
named in the README's prose (in backticks): that is the README saying which file to provide first.
So a README command either runs as written or says which file the user must provide first.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import io
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

from harness_adapters.cli import build_parser
from tagavlm_plugin.config_utils import ConfigError, load_config, read_yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
README = REPO_ROOT / "README.md"

FENCE = re.compile(r"^```")
CLI_MODULE = "harness_adapters.cli"
LAUNCHERS = ("accelerate", "torchrun")
PLACEHOLDER_PREFIX = "/path/to/"
ASSIGNMENT = re.compile(r"^(?:export\s+)?([A-Z_][A-Z0-9_]*)=")
VARIABLE = re.compile(r"\$\{?([A-Z_][A-Z0-9_]*)\}?")
PATH_LIKE = re.compile(r"(?<![\w$/.-])((?:\.{1,2}/)?[\w.-]+(?:/[\w.-]+)+)/?")
"""Relative paths (``a/b``, ``../shared/data``) inside a non-``tagavlm`` line; they count as written."""

INPUT_FLAGS = ("--config", "--config_file", "--data-dir", "--checkpoint", "--results", "--aug",
               "--aug-connectivity", "--image-store-path", "--views-path")
"""Flags whose value is a file or folder the command reads."""
READ_OVERRIDES = ("agent_options.checkpoint", "agent_options.tokenizer", "agent_options.image_store.path",
                  "agent_options.image_store.skybox_root", "model.init_from", "model.tokenizer", "data.train",
                  "data.image_store.path", "data.image_store.skybox_root", "validation.data_dir")
"""``--set`` keys whose value (a path, or a YAML list of paths) is read by the command."""
OUTPUT_FLAGS = ("--output",)
OUTPUT_OVERRIDES = ("checkpoint.output_dir", "output")
"""``--set`` keys whose value is a folder the command writes."""
MIN_COMMANDS = 12
"""The README documents at least this many commands (so the test cannot pass on an empty README)."""
REQUIRED_SUBCOMMANDS = ("eval", "demo", "convert", "build-sap", "train", "plot", "decisions", "outcomes")


@dataclass
class Command:
    """One command line of a code block: where it is and the ``tagavlm`` argv it runs."""

    line_no: int
    text: str
    argv: list[str]
    launcher_config: str | None = None


@dataclass
class ReadmeScan:
    commands: list[Command] = field(default_factory=list)
    other_lines: list[tuple[int, str]] = field(default_factory=list)
    assigned: set[str] = field(default_factory=set)
    prose: str = ""


def logical_lines(block: list[tuple[int, str]]) -> list[tuple[int, str]]:
    """Join backslash continuations; the line number is the first physical line's."""
    out: list[tuple[int, str]] = []
    pending: tuple[int, str] | None = None
    for no, line in block:
        if pending is not None:
            no, line = pending[0], pending[1] + " " + line.strip()
        if line.rstrip().endswith("\\"):
            pending = (no, line.rstrip()[:-1])
            continue
        pending = None
        out.append((no, line))
    if pending is not None:
        out.append(pending)
    return out


def scan_readme(text: str) -> ReadmeScan:
    """Split the README into its code-block command lines, other code lines and prose."""
    scan = ReadmeScan()
    prose: list[str] = []
    block: list[tuple[int, str]] | None = None
    language = ""
    for no, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line):
            if block is None:
                block, language = [], line[3:].strip()
            else:
                if language not in ("python", "yaml", "text"):
                    for lno, logical in logical_lines(block):
                        _classify(scan, lno, logical)
                block = None
            continue
        if block is None:
            prose.append(line)
        else:
            block.append((no, line))
    scan.prose = "\n".join(prose)
    return scan


def _classify(scan: ReadmeScan, no: int, line: str) -> None:
    try:
        tokens = shlex.split(line, comments=True)
    except ValueError:
        scan.other_lines.append((no, line))
        return
    if not tokens:
        return
    while tokens and ASSIGNMENT.match(tokens[0]):
        scan.assigned.add(ASSIGNMENT.match(tokens[0]).group(1))
        tokens = tokens[1:]
    if not tokens:
        return
    command = _tagavlm_argv(tokens)
    if command is None:
        scan.other_lines.append((no, line))
    else:
        argv, launcher_config = command
        scan.commands.append(Command(no, line.strip(), argv, launcher_config))


def _tagavlm_argv(tokens: list[str]) -> tuple[list[str], str | None] | None:
    """The argv after ``tagavlm`` / ``-m harness_adapters.cli``, and a launcher's ``--config_file``."""
    head = Path(tokens[0]).name
    if head == "tagavlm":
        return tokens[1:], None
    if head.startswith("python") or head in LAUNCHERS:
        for i in range(len(tokens) - 1):
            if tokens[i] == "-m" and tokens[i + 1] == CLI_MODULE:
                before = tokens[:i]
                config = before[before.index("--config_file") + 1] if "--config_file" in before else None
                return tokens[i + 2:], config
    return None


@functools.cache
def _parser() -> argparse.ArgumentParser:
    return build_parser()


def parse(argv: list[str]) -> argparse.Namespace:
    """Parse with the real ``tagavlm`` parser; argparse's usage error becomes a ValueError."""
    if any(arg in ("-h", "--help") for arg in argv):
        raise ValueError("--help exits before running anything; show the command itself")
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            args = _parser().parse_args(argv)
    except SystemExit:
        raise ValueError(stderr.getvalue().strip().splitlines()[-1]) from None
    config = getattr(args, "config", None)
    if config is not None and not Path(config).is_absolute():
        args.config = REPO_ROOT / config  # shipped configs are named relative to the repository root
    return args


def _overrides(args: argparse.Namespace) -> list[str]:
    return list(getattr(args, "overrides", None) or getattr(args, "set", None) or [])


def _store_paths(store: object) -> list[object]:
    return [store.path, store.views_path, store.skybox_root]


def config_inputs(args: argparse.Namespace) -> list[str]:
    """Load the config the command would run with (``--config`` + ``--set``) and return the files
    and folders it names as inputs; raises what the command would raise for a bad config."""
    paths: list[object] = []
    if args.command == "eval":
        from harness_adapters.builtin.evaluate import config_from_args
        from harness_adapters.builtin.tagavlm_factory import AGENT_NAME, agent_config_from_eval_config

        cfg = config_from_args(args)
        if cfg.agent == AGENT_NAME:
            agent = agent_config_from_eval_config(cfg)
            paths += [agent.checkpoint, agent.tokenizer, *_store_paths(agent.image_store)]
    elif args.command == "train":
        from harness_adapters.cli.train import make_validation_callback
        from tagavlm_plugin.training.config import TrainConfig

        cfg = load_config(TrainConfig, args.config, _overrides(args))
        if cfg.validation.every_steps and cfg.validation.data_dir is None and args.data_dir is None:
            make_validation_callback(cfg, None)  # raises the command's own error before touching data
        paths += [cfg.model.init_from, cfg.model.tokenizer, *cfg.data.train, *_store_paths(cfg.data.image_store),
                  cfg.validation.data_dir]
    elif args.command == "demo":
        from harness_adapters.demo.pipeline import load_demo_config

        load_demo_config(args.config, _overrides(args), cache_dir=args.cache, output_dir=args.output)
    return [str(path) for path in paths if path is not None]


def _set_values(overrides: list[str], keys: tuple[str, ...]) -> list[str]:
    return [item.split("=", 1)[1] for item in overrides if "=" in item and item.split("=", 1)[0] in keys]


def read_paths(cmd: Command, args: argparse.Namespace) -> list[str]:
    """Files and folders the command reads, from its flags (and convert's source)."""
    argv = cmd.argv
    paths = [argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg in INPUT_FLAGS]
    paths += [arg.split("=", 1)[1] for arg in argv if "=" in arg and arg.split("=", 1)[0] in INPUT_FLAGS]
    for value in _set_values(_overrides(args), READ_OVERRIDES):
        parsed = yaml.safe_load(value) if "$" not in value else value
        paths += [str(v) for v in (parsed if isinstance(parsed, list) else [parsed]) if v is not None]
    if args.command == "convert":
        paths.append(str(args.src))
    if cmd.launcher_config is not None:
        paths.append(cmd.launcher_config)
    return paths


def written_paths(cmd: Command, args: argparse.Namespace) -> list[str]:
    """Folders the command writes: ``--output``, convert's destination, a run's output folder."""
    argv = cmd.argv
    out = [argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg in OUTPUT_FLAGS]
    out += _set_values(_overrides(args), OUTPUT_OVERRIDES)
    if args.command == "convert":
        out.append(str(args.dst))
    config = getattr(args, "config", None)
    if config is not None and Path(config).is_file():
        data = read_yaml(config)
        out += [str(v) for v in (data.get("output"), (data.get("checkpoint") or {}).get("output_dir")) if v]
    return out


def _norm(path: str) -> str:
    return str(Path(path)).rstrip("/")


def _covered(path: str, written: set[str]) -> bool:
    p = _norm(path)
    return any(p == w or p.startswith(w + "/") for w in written)


def _available(path: str, written: set[str]) -> bool:
    """A placeholder, a shipped file or something an earlier command writes."""
    return ("$" in path or path.startswith(PLACEHOLDER_PREFIX) or (REPO_ROOT / path).exists()
            or _covered(path, written))


def check_readme(text: str) -> tuple[list[str], list[Command]]:
    """Problems of the README ``text`` (one line each, naming the README line) and its commands."""
    scan = scan_readme(text)
    problems: list[str] = []
    written: set[str] = set()
    other = iter(sorted(scan.other_lines))
    pending_other = next(other, None)
    for cmd in scan.commands:
        while pending_other is not None and pending_other[0] < cmd.line_no:
            written.update(_norm(m) for m in PATH_LIKE.findall(pending_other[1]))
            pending_other = next(other, None)
        where = f"README line {cmd.line_no} ({cmd.text[:70]})"
        try:
            args = parse(cmd.argv)
        except ValueError as exc:
            problems.append(f"{where}: {exc}")
            continue
        for name in VARIABLE.findall(cmd.text):
            if name not in scan.assigned and f"${name}" not in scan.prose:
                problems.append(f"{where}: placeholder ${name} is neither assigned in a code block nor explained")
        unmarked = [path for path in read_paths(cmd, args) if not _available(path, written)]
        problems += [f"{where}: {path} is not shipped, not written by an earlier command and not a "
                     f"placeholder ($NAME or {PLACEHOLDER_PREFIX}...)" for path in unmarked]
        if not unmarked:  # a missing config file is reported once, above
            try:
                named = config_inputs(args)
            except (ConfigError, FileNotFoundError, ValueError) as exc:
                problems.append(f"{where}: {exc}")
                named = []
            problems += [f"{where}: its config reads {path}, which the README neither ships, writes earlier, "
                         "marks as a placeholder nor names as a file to provide" for path in named
                         if not _available(path, written) and f"`{path}" not in scan.prose]
        written.update(_norm(p) for p in written_paths(cmd, args))
    return problems, scan.commands


def test_every_readme_command_parses_and_names_existing_or_marked_files():
    problems, commands = check_readme(README.read_text(encoding="utf-8"))
    assert not problems, "\n".join(problems)
    assert len(commands) >= MIN_COMMANDS, f"only {len(commands)} commands found in README code blocks"
    subcommands = {cmd.argv[0] for cmd in commands if cmd.argv}
    missing = [name for name in REQUIRED_SUBCOMMANDS if name not in subcommands]
    assert not missing, f"README shows no command for: {', '.join(missing)}"


def _readme(*lines: str, prose: str = "") -> str:
    return prose + "\n\n```bash\n" + "\n".join(lines) + "\n```\n"


@pytest.mark.parametrize("line, expected", [
    ("tagavlm eval --agent random --no-such-flag", "unrecognized arguments: --no-such-flag"),
    ("tagavlm evaluate --agent random", "invalid choice: 'evaluate'"),
    ("python -m harness_adapters.cli train --config eval_configs/train_stage2_r2r.yaml --stps 3",
     "unrecognized arguments: --stps 3"),
    ("tagavlm eval --config eval_configs/no_such_config.yaml", "eval_configs/no_such_config.yaml is not shipped"),
    ("accelerate launch --config_file eval_configs/accelerate_nope.yaml -m harness_adapters.cli train "
     "--config eval_configs/train_stage2_r2r.yaml", "eval_configs/accelerate_nope.yaml is not shipped"),
    ("tagavlm eval --agent random --data-dir data/mine", "data/mine is not shipped"),
    ("tagavlm eval --agent random --data-dir $NOWHERE", "placeholder $NOWHERE"),
    ("tagavlm eval --agent random --set batch_sz=4", "unknown config key batch_sz"),
    ("tagavlm eval --agent tagavlm --set agent_options.checkpoint=checkpoints/absent", "checkpoints/absent is not"),
    ("tagavlm train --config eval_configs/train_stage2_r2r.yaml --set 'data.train=[/path/to/sap, data/sap/x]'",
     "data/sap/x is not shipped"),
    ("tagavlm train --config eval_configs/train_stage2_r2r.yaml --set optim.lrr=1", "unknown config key"),
    ("tagavlm eval --agent tagavlm --set agent_options.decod=generate", "agent_options"),
    ("tagavlm demo --set train.max_stepz=3", "unknown config key"),
    ("tagavlm eval --help", "--help exits"),
    ("tagavlm train --config eval_configs/train_stage2_r2r.yaml", "validation.every_steps is set"),
])
def test_a_bad_command_fails_the_check(line, expected):
    problems, commands = check_readme(_readme(line))
    assert len(commands) == 1
    assert len(problems) == 1 and expected in problems[0], problems


@pytest.mark.parametrize("readme", [
    _readme("tagavlm eval --agent random --data-dir $DATA", prose="`$DATA` is your data folder."),
    _readme("DATA=/path/to/data", "tagavlm eval --agent random --data-dir $DATA"),
    _readme("tagavlm eval --agent random --data-dir /path/to/data --output runs/r",
            "tagavlm plot --results runs/r/results.jsonl --data-dir /path/to/data --output runs/r/maps"),
    _readme("python -m harness_adapters.synthetic data/world --houses 3",
            "tagavlm eval --agent random --data-dir data/world --split val_unseen"),
    _readme("tagavlm convert /path/to/ckpt checkpoints/mine",
            "tagavlm decisions --checkpoint checkpoints/mine --data-dir /path/to/data"),
    _readme("tagavlm train --config eval_configs/train_stage2_r2r.yaml --data-dir /path/to/data",
            "tagavlm eval --agent tagavlm --data-dir /path/to/data "
            "--set agent_options.checkpoint=runs/train_stage2_r2r/final "
            "--set agent_options.image_store.path=/path/to/views",
            "tagavlm decisions --checkpoint runs/train_stage2_r2r/final --data-dir /path/to/data",
            prose="Provide `runs/train_stage1_r2r_aug/final`, `data/sap/r2r_train`, `data/views` and "
                  "`data/matterport_skybox` first."),
    _readme("tagavlm eval \\", "    --agent stop --data-dir /path/to/data   # a comment"),
])
def test_marked_shipped_and_written_paths_pass(readme):
    problems, commands = check_readme(readme)
    assert commands and not problems, problems


def test_files_a_shipped_config_reads_must_be_named_in_the_prose():
    line = "tagavlm train --config eval_configs/train_stage1_r2r_aug.yaml"
    problems, _ = check_readme(_readme(line))
    unnamed = sorted(p.split(" reads ")[1].split(",")[0] for p in problems)
    assert unnamed == ["checkpoints/llava-ov-0.5b-tagavlm", "data/matterport_skybox", "data/sap/stage1_r2r_aug",
                       "data/views"], problems
    written = _readme("tagavlm convert /path/to/base checkpoints/llava-ov-0.5b-tagavlm",
                      "tagavlm build-sap --data-dir /path/to/data --output data/sap/stage1_r2r_aug", line,
                      prose="Provide `data/views` and `data/matterport_skybox/` first.")
    assert check_readme(written)[0] == []


def test_python_blocks_are_not_commands():
    text = "```python\nfrom harness_adapters.duet import TagaVLMDuetAgent  # tagavlm eval --bogus\n```\n"
    assert check_readme(text) == ([], [])
