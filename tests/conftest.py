"""Shared test fixtures: the repository root on ``sys.path`` and the real-data location.

Importing ``harness_adapters`` registers its DUET-dict observation converter for every test.

Real R2R data is never copied into the repository. Tests that need it take the ``data_dir``
fixture, which reads ``TAGAVLM_DATA_DIR`` (a folder holding ``r2r/`` and ``connectivity/``) or
falls back to ``../shared/data`` next to the repository, and skips with instructions otherwise.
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


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """Folder with ``r2r/`` and ``connectivity/``; skips the test when it is absent."""
    root = Path(os.environ.get("TAGAVLM_DATA_DIR", DEFAULT_DATA_DIR))
    if not (root / "r2r").is_dir() or not (root / "connectivity").is_dir():
        pytest.skip(
            f"R2R data not found at {root}; set TAGAVLM_DATA_DIR to a folder with r2r/ and connectivity/"
        )
    return root
