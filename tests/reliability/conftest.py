"""Prints the reliability counters (inputs tried, refused cleanly, tracebacks, files changed)."""
from __future__ import annotations

from tests.reliability.fuzzing import COUNTS


def pytest_terminal_summary(terminalreporter):
    if COUNTS.tried:
        terminalreporter.write_line(COUNTS.summary())
