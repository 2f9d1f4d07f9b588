"""``tagavlm`` for the sharded-eval tests, run by ``torchrun`` (or alone): the test agents registered.

Writes its PID to ``$TAGAVLM_TEST_PID_DIR/rank{RANK}.pid`` when that is set, so a test can kill one rank.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from harness_adapters.cli import main  # noqa: E402
from tests.adapters import test_builtin_eval  # noqa: E402,F401 - registers the slow shortest agent

PID_DIR_ENV = "TAGAVLM_TEST_PID_DIR"

if __name__ == "__main__":
    pid_dir = os.environ.get(PID_DIR_ENV)
    if pid_dir:
        Path(pid_dir, f"rank{os.environ.get('RANK', '0')}.pid").write_text(str(os.getpid()))
    sys.exit(main(sys.argv[1:]))
