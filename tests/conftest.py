"""Shared test fixtures: the repository root on ``sys.path`` and the real-data location.

Importing ``harness_adapters`` registers its DUET-dict observation converter for every test.

Real R2R data is never copied into the repository. Tests that need it take the ``data_dir``
fixture, which reads ``TAGAVLM_DATA_DIR`` (a folder holding ``r2r/`` and ``connectivity/``) or
falls back to ``../shared/data`` next to the repository, and skips with instructions otherwise.
A skip whose reason names ``TAGAVLM_DATA_DIR`` is a skip for lack of data: the run's closing lines
count them (just above pytest's own ``N passed, M skipped`` line, which stays last).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

# Plugin tests hand DUET-shaped dicts straight to the agents, as a DUET user does; importing the
# adapters registers the converter that turns them into agent_api.Observation.
import harness_adapters  # noqa: E402, F401

DEFAULT_DATA_DIR = REPO_ROOT.parent / "shared" / "data"
DATA_ENV = "TAGAVLM_DATA_DIR"
"""Named in the reason of every skip for lack of data (what :func:`pytest_terminal_summary` counts)."""


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """Folder with ``r2r/`` and ``connectivity/``; skips the test when it is absent."""
    root = Path(os.environ.get(DATA_ENV, DEFAULT_DATA_DIR))
    if not (root / "r2r").is_dir() or not (root / "connectivity").is_dir():
        pytest.skip(f"R2R data not found at {root}; set {DATA_ENV} to a folder with r2r/ and connectivity/")
    return root


def data_skips(reports: list) -> int:
    """How many of the ``skipped`` test reports were skipped for lack of data (their reason names
    ``TAGAVLM_DATA_DIR``)."""
    count = 0
    for report in reports:
        longrepr = getattr(report, "longrepr", None)
        reason = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
        count += DATA_ENV in reason
    return count


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """After every other summary section (the outermost wrapper ends last), say how many tests were
    skipped for lack of R2R data; pytest's ``N passed, M skipped in ...`` line still closes the run."""
    result = yield
    skipped = data_skips(terminalreporter.stats.get("skipped", []))
    if skipped:
        terminalreporter.write_line(
            f"{skipped} test{'s' if skipped != 1 else ''} skipped: no R2R data "
            f"(set {DATA_ENV}=/path/to/data, a folder with r2r/ and connectivity/)", yellow=True)
    return result
