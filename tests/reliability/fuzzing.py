"""Shared machinery of the reliability tests: feed ``tagavlm`` a bad input, check it is refused cleanly.

A clean refusal is: exit status 2, a ``tagavlm <command>: error: ...`` line on stderr that names the
offending file (or field), no traceback, and no pre-existing file changed (SHA-256 before/after).
Every call is counted in :data:`COUNTS`; ``conftest.py`` prints the totals at the end of the run, so
the counts quoted in a closing note come from the test run itself.

Use::

    from tests.reliability.fuzzing import expect_refusal
    expect_refusal(["eval", "--config", str(cfg)], names=["R2R_val_unseen.json"], protect=[data_dir])
"""
from __future__ import annotations

import contextlib
import hashlib
import io
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

EXIT_USAGE = 2


@dataclass
class FuzzCounts:
    """Totals over the session: what the closing note quotes."""

    tried: int = 0
    refused_cleanly: int = 0
    tracebacks: int = 0
    files_changed: int = 0

    def summary(self) -> str:
        return (f"reliability: inputs tried {self.tried}, refused cleanly {self.refused_cleanly}, "
                f"tracebacks {self.tracebacks}, files changed {self.files_changed}")


COUNTS = FuzzCounts()


@dataclass(frozen=True)
class CliRun:
    returncode: int
    stdout: str
    stderr: str


def run_cli(argv: Sequence[str]) -> CliRun:
    """``tagavlm ARGV`` in this process (argparse's ``SystemExit`` becomes the return code)."""
    from harness_adapters.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse usage errors
            code = exc.code if isinstance(exc.code, int) else 1
    return CliRun(int(code or 0), out.getvalue(), err.getvalue())


def snapshot(paths: Iterable[Path]) -> dict[Path, str]:
    """SHA-256 of every file under ``paths`` (files or folders; missing paths are skipped)."""
    digests: dict[Path, str] = {}
    for root in paths:
        root = Path(root)
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else []
        for f in files:
            digests[f] = hashlib.sha256(f.read_bytes()).hexdigest()
    return digests


def expect_refusal(argv: Sequence[str], *, names: str | Sequence[str] = (), protect: Iterable[Path] = ()) -> str:
    """Run ``tagavlm ARGV``; assert a clean refusal naming every string of ``names``; return stderr.

    ``protect``: files or folders that must be byte-identical afterwards (files under a protected
    folder that the command creates are allowed only if it refuses before writing: any new or
    changed file counts as a change).
    """
    protect = list(protect)
    names = [names] if isinstance(names, str) else list(names)
    before = snapshot(protect)
    COUNTS.tried += 1
    run = run_cli(argv)
    after = snapshot(protect)
    if "Traceback (most recent call last)" in run.stderr:
        COUNTS.tracebacks += 1
    if after != before:
        COUNTS.files_changed += 1
    changed = sorted(str(p) for p in set(before) | set(after) if before.get(p) != after.get(p))
    assert "Traceback (most recent call last)" not in run.stderr, f"tagavlm {list(argv)} crashed:\n{run.stderr}"
    assert run.returncode == EXIT_USAGE, f"exit {run.returncode}, not {EXIT_USAGE}: {run.stderr or run.stdout}"
    lines = [line for line in run.stderr.splitlines() if ": error: " in line]
    assert lines, f"no 'tagavlm <cmd>: error:' line on stderr: {run.stderr!r}"
    for name in names:
        assert name in run.stderr, f"the error does not name {name!r}: {run.stderr!r}"
    assert not changed, f"files changed by a refused command: {changed}"
    COUNTS.refused_cleanly += 1
    return run.stderr
