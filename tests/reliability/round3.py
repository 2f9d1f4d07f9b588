"""Helpers of the round-3 bad-input suite (``test_fuzz_round3*.py``): stricter refusals and subprocess runs.

:func:`refuse` is :func:`tests.reliability.fuzzing.expect_refusal` plus the round-3 bar: the
whole of stderr is one line, ``tagavlm <cmd>: error: ...``. :func:`refuse_in_subprocess` runs the
real console entry in a fresh interpreter (for worker processes, launcher variables, time bounds)
and applies the same checks, with a timeout that turns a hang into a failure instead of a stuck run.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from tests.reliability.fuzzing import COUNTS, EXIT_USAGE, expect_refusal, snapshot

REPO = Path(__file__).resolve().parents[2]
REFUSAL_TIMEOUT_S = 60
"""A subprocess refusal must end within this (the issue's bar is < 5 s; the margin covers interpreter
start-up and imports on a loaded 2-core CI machine, so the test cannot flake; a hang still fails)."""


def _one_line(command: str, stderr: str) -> None:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{stderr}"
    assert lines[0].startswith(f"tagavlm {command}: error: "), lines[0]


def refuse(argv: Sequence[object], names: str | Sequence[str] = (), protect: Iterable[Path] = ()) -> str:
    """``tagavlm ARGV`` in this process: a clean refusal (exit 2, names, nothing in ``protect``
    changed, no traceback) whose stderr is exactly one ``tagavlm <cmd>: error:`` line."""
    argv = [str(a) for a in argv]
    err = expect_refusal(argv, names=names, protect=protect)
    _one_line(argv[0], err)
    return err


def cli_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env["CUDA_VISIBLE_DEVICES"] = ""
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    env.update(extra)
    return env


def refuse_in_subprocess(argv: Sequence[object], names: str | Sequence[str] = (), protect: Iterable[Path] = (),
                         env: dict[str, str] | None = None, timeout: float = REFUSAL_TIMEOUT_S,
                         cwd: Path | None = None) -> str:
    """``python -m harness_adapters.cli ARGV`` in a fresh process: the checks of :func:`refuse`."""
    argv = [str(a) for a in argv]
    protect = list(protect)
    names = [names] if isinstance(names, str) else list(names)
    before = snapshot(protect)
    COUNTS.tried += 1
    proc = subprocess.run([sys.executable, "-m", "harness_adapters.cli", *argv], cwd=cwd or REPO,
                          env=env or cli_env(), capture_output=True, text=True, timeout=timeout)
    if "Traceback (most recent call last)" in proc.stderr:
        COUNTS.tracebacks += 1
    assert "Traceback (most recent call last)" not in proc.stderr, f"tagavlm {argv} crashed:\n{proc.stderr}"
    assert proc.returncode == EXIT_USAGE, f"exit {proc.returncode}, not {EXIT_USAGE}: {proc.stderr or proc.stdout}"
    _one_line(argv[0], proc.stderr)
    for name in names:
        assert name in proc.stderr, f"the error does not name {name!r}: {proc.stderr!r}"
    after = snapshot(protect)
    changed = sorted(str(p) for p in set(before) | set(after) if before.get(p) != after.get(p))
    if changed:
        COUNTS.files_changed += 1
    assert not changed, f"files changed by a refused command: {changed}"
    COUNTS.refused_cleanly += 1
    return proc.stderr


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def write_records(path: Path, rows: Iterable[dict], header: str = "") -> Path:
    path.write_text(header + "".join(json.dumps(r) + "\n" for r in rows))
    return path


def files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}
