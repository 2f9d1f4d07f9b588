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
import os
import re
import shlex
import subprocess
import sys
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
        from harness_adapters.builtin.tagavlm_factory import AGENT_NAME, agent_config_from_eval_config
        from harness_adapters.cli.eval import config_from_args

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
    if args.command == "compare":
        paths += [str(path) for path in args.inputs]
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


# ------------------------------------------------------------------ running the README's data-free blocks
ACTIVATION = "source .venv/bin/activate"
"""The README's activation step. Activating puts the venv's ``bin/`` first on ``PATH``; the runner does
the same with the folder of the interpreter running the tests (``make test`` runs ``.venv/bin/python``)."""
SHIPPED_DIRS = ("eval_configs",)
"""Repository folders a data-free command may read (linked into the folder the commands run in)."""
NOT_RUN = {"demo": "the full demo takes 10-20 min; tests/adapters/test_demo.py runs it at CI size"}
SETUP_LINE = re.compile(r"^python -(?:c |m harness_adapters\.synthetic )")
"""The non-``tagavlm`` lines that write the toy inputs (the synthetic world, the test checkpoint)."""
MUST_RUN = ("eval", "decisions", "build-sap", "train")
"""Subcommands the data-free blocks include (so the runner cannot pass by finding nothing to run)."""
COMMAND_TIMEOUT_S = 900


@dataclass
class Step:
    """One README line the runner executes, and the paths it writes."""

    line_no: int
    text: str
    command: Command | None
    writes: list[str]


def _shipped(path: str) -> bool:
    return Path(path).parts[:1] in [(d,) for d in SHIPPED_DIRS] and (REPO_ROOT / path).exists()


def runnable_steps(text: str) -> list[Step]:
    """The code-block lines that need no external data, in README order: the setup lines, and every
    ``tagavlm`` command (no launcher, no placeholder, not in :data:`NOT_RUN`) whose inputs are shipped
    configs or written by an earlier runnable line."""
    scan = scan_readme(text)
    entries = sorted([(c.line_no, c.text, c) for c in scan.commands]
                     + [(no, line.strip(), None) for no, line in scan.other_lines], key=lambda e: e[0])
    local: set[str] = set()
    steps: list[Step] = []
    for no, line, cmd in entries:
        if cmd is None:
            if SETUP_LINE.match(line):
                steps.append(Step(no, line, None, [_norm(m) for m in PATH_LIKE.findall(line)]))
                local.update(steps[-1].writes)
            continue
        head = Path(shlex.split(line, comments=True)[0]).name
        if head in LAUNCHERS or "$" in line or PLACEHOLDER_PREFIX in line or cmd.argv[0] in NOT_RUN:
            continue
        args = parse(cmd.argv)
        try:
            inputs = read_paths(cmd, args) + config_inputs(args)
        except (ConfigError, FileNotFoundError, ValueError):
            continue  # test_every_readme_command_parses... reports it
        if all(_shipped(path) or _covered(path, local) for path in inputs):
            steps.append(Step(no, line, cmd, _run_writes(cmd, args)))
            local.update(steps[-1].writes)
    return steps


def _run_writes(cmd: Command, args: argparse.Namespace) -> list[str]:
    """What the command writes when it runs: its ``--output`` (or convert's destination), else the last
    ``--set`` of an output key, else its config's own output folder."""
    out = [cmd.argv[i + 1] for i, arg in enumerate(cmd.argv[:-1]) if arg in OUTPUT_FLAGS]
    if args.command == "convert":
        out.append(str(args.dst))
    overridden = _set_values(_overrides(args), OUTPUT_OVERRIDES)
    if not out and overridden:
        out.append(overridden[-1])
    elif not out:
        out = [p for p in written_paths(cmd, args) if p not in out]
    return [_norm(p) for p in out]


def activated_env() -> dict[str, str]:
    """The environment after the README's activation step (and this checkout's code importable)."""
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory) -> tuple[Path, dict[int, str]]:
    """Run the README's data-free lines, as written, one shell each, in a fresh folder holding only the
    shipped configs; returns the folder and each line's stdout (a file: not a terminal)."""
    if not (Path(sys.executable).parent / "tagavlm").exists():
        pytest.skip(f"no tagavlm console script next to {sys.executable}: install the package (make install)")
    cwd = tmp_path_factory.mktemp("readme")
    for name in SHIPPED_DIRS:
        (cwd / name).symlink_to(REPO_ROOT / name)
    env = activated_env()
    outputs: dict[int, str] = {}
    for step in runnable_steps(README.read_text(encoding="utf-8")):
        out_path = cwd / f".stdout_{step.line_no}"
        with open(out_path, "w", encoding="utf-8") as out:
            proc = subprocess.run(["bash", "-c", step.text], cwd=cwd, env=env, stdout=out, stderr=subprocess.PIPE,
                                  text=True, timeout=COMMAND_TIMEOUT_S)
        outputs[step.line_no] = out_path.read_text(encoding="utf-8")
        assert proc.returncode == 0, (f"README line {step.line_no} ({step.text[:80]}) exited {proc.returncode}:\n"
                                      f"{outputs[step.line_no][-2000:]}\n{proc.stderr[-3000:]}")
        missing = [path for path in step.writes if not (cwd / path).exists()]
        assert not missing, f"README line {step.line_no} did not write {missing}"
    return cwd, outputs


def test_the_readme_activates_the_venv_before_its_first_command():
    text = README.read_text(encoding="utf-8")
    scan = scan_readme(text)
    lines = text.splitlines()
    activation = next((i for i, line in enumerate(lines, start=1) if ACTIVATION in line), None)
    assert activation is not None, f"the README never says `{ACTIVATION}`"
    assert activation < min(cmd.line_no for cmd in scan.commands)


def test_the_data_free_blocks_are_the_toy_path():
    steps = runnable_steps(README.read_text(encoding="utf-8"))
    ran = {step.command.argv[0] for step in steps if step.command is not None}
    assert set(MUST_RUN) <= ran, f"the runner finds only {sorted(ran)} to run"
    assert sum(step.command is None for step in steps) == 2  # the synthetic world and the test checkpoint


def test_readme_data_free_blocks_run_as_written(readme_run):
    """The toy path end to end; the world generator, ``train`` and ``decisions`` with stdout to a file print
    progress lines, and ``train`` says where the model went."""
    cwd, outputs = readme_run
    steps = {step.line_no: step for step in runnable_steps(README.read_text(encoding="utf-8"))}
    for no, out in outputs.items():
        cmd = steps[no].command
        if cmd is None:
            if "harness_adapters.synthetic" in steps[no].text:
                assert re.search(r"^world: house (\d+)/\1 \|", out, re.M), out
            continue
        if cmd.argv[0] == "train":
            args = parse(cmd.argv)
            final = f"{_set_values(_overrides(args), ('checkpoint.output_dir',))[-1]}/final"
            assert re.search(r"^train: step (\d+)/\1 \| loss \d+\.\d+ \| lr \S+ \| samples/s \S+ .*\| ETA ",
                             out, re.M), out
            assert out.rstrip().splitlines()[-1] == f"wrote {final}", out
            assert (cwd / final / "config.json").is_file()
        if cmd.argv[0] == "decisions":
            assert re.search(r"^decisions: sample (\d+)/\1 \|", out, re.M), out


def _cli(cwd: Path, monkeypatch, capsys, line: str) -> tuple[int, str]:
    """Run a README-style ``tagavlm`` line in-process from ``cwd``: (exit status, stderr)."""
    from harness_adapters.cli import main

    monkeypatch.chdir(cwd)
    capsys.readouterr()
    code = main(shlex.split(line)[1:])
    return code, capsys.readouterr().err.strip()


RELATIVE = "(relative paths resolve against the current directory {cwd})"


def test_training_without_its_inputs_names_the_field_and_leaves_no_folder(readme_run, monkeypatch, capsys):
    cwd, _ = readme_run
    code, err = _cli(cwd, monkeypatch, capsys, "tagavlm train --config eval_configs/train_stage1_r2r_aug.yaml")
    assert code == 2
    assert err.startswith("tagavlm train: error: model.init_from: folder not found: checkpoints/llava-ov-0.5b-tagavlm "
                          + RELATIVE.format(cwd=cwd)), err
    assert "tagavlm convert" in err and not (cwd / "runs" / "train_stage1_r2r_aug").exists()
    code, err = _cli(cwd, monkeypatch, capsys,
                     "tagavlm train --config eval_configs/train_stage2_r2r.yaml --data-dir data/world")
    assert code == 2 and "model.init_from: folder not found: runs/train_stage1_r2r_aug/final" in err, err
    code, err = _cli(cwd, monkeypatch, capsys,
                     "tagavlm train --config eval_configs/train_stage2_r2r.yaml --data-dir data/world "
                     "--set model.init_from=checkpoints/tiny --set data.train=[data/sap/world_train]")
    assert code == 2 and f"data.image_store.path: not found: data/views {RELATIVE.format(cwd=cwd)}" in err, err


def test_a_failed_training_start_leaves_no_lock(readme_run, monkeypatch, capsys):
    cwd, _ = readme_run
    code, err = _cli(cwd, monkeypatch, capsys,
                     "tagavlm train --config eval_configs/train_stage2_r2r.yaml --data-dir data/world "
                     "--set model.init_from=checkpoints/tiny --set data.train=[data/sap/world_train] "
                     "--set data.image_store.path=data/world/images --set data.image_store.ext=png "
                     "--set data.image_store.skybox_root=null --set distributed.strategy=fsdp "
                     "--set checkpoint.output_dir=runs/failed_start/train")
    assert code == 2 and "validation.every_steps" in err, err  # refused in setup, after the folder was locked
    assert not (cwd / "runs" / "failed_start").exists()


def test_a_missing_released_checkpoint_hints_at_convert_from_any_folder(readme_run, monkeypatch, capsys):
    """The DUET case: a shipped config passed by absolute path from another folder (``map_nav_src/``):
    its relative paths resolve against that folder, and the error says so."""
    cwd, _ = readme_run
    elsewhere = cwd / "map_nav_src"
    elsewhere.mkdir(exist_ok=True)
    config = REPO_ROOT / "eval_configs" / "r2r_val_unseen_tagavlm_0.5b.yaml"
    code, err = _cli(elsewhere, monkeypatch, capsys, f"tagavlm eval --config {config} --data-dir ../data/world")
    assert code == 2
    assert err == ("tagavlm eval: error: checkpoint: folder not found: checkpoints/tagavlm-0.5b "
                   f"{RELATIVE.format(cwd=elsewhere)}; a released checkpoint loads as it is or converted: "
                   "`tagavlm convert SRC checkpoints/tagavlm-0.5b`"), err
    assert list(elsewhere.iterdir()) == []  # the refused run left no output folder


def test_convert_of_a_missing_folder_fails_before_the_heavy_imports(tmp_path):
    line = next(cmd for cmd in scan_readme(README.read_text(encoding="utf-8")).commands
                if cmd.argv[0] == "convert" and PLACEHOLDER_PREFIX in cmd.text)
    script = ("import sys; from harness_adapters.cli import main; code = main(sys.argv[1:]); "
              "print(code, 'torch' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", script, *line.argv], cwd=tmp_path, env=activated_env(),
                          capture_output=True, text=True, timeout=120)
    src = line.argv[1]
    assert proc.stdout.split() == ["2", "False"], proc.stdout + proc.stderr
    assert proc.stderr.strip() == f"tagavlm convert: error: SRC: folder not found: {src}"
    assert not (tmp_path / line.argv[2]).exists()


def test_a_run_without_data_says_how_many_tests_it_skipped_for_it(tmp_path):
    """The README's promise about ``make test`` on a clone without R2R data: the count and how to set it,
    just above pytest's own closing line (which CI reads, so it stays last)."""
    env = {**activated_env(), "TAGAVLM_DATA_DIR": str(tmp_path / "no-data")}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           "tests/adapters/test_builtin_connectivity.py::test_real_data_counts"],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    lines = proc.stdout.strip().splitlines()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert re.fullmatch(r"1 skipped in [\d.]+s( \(.*\))?", lines[-1]), lines[-3:]
    assert lines[-2] == ("1 test skipped: no R2R data (set TAGAVLM_DATA_DIR=/path/to/data, a folder with r2r/ and "
                         "connectivity/)"), lines[-3:]
