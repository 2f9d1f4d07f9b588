"""The CLI's error contract: a user error is one line and exit 2, anything else a traceback (a bug).

Also: a reader that closes stdout early (``tagavlm ... | head``) ends the command quietly.
"""
from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harness_adapters.cli import BUG_REPORT_LINE, EXIT_BROKEN_PIPE, EXIT_BUG, list_adapters
from tagavlm_plugin.checkpoints import CheckpointError
from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.errors import UserInputError, is_user_error, user_message
from tagavlm_plugin.image_stores import ImageStoreError, compose_side_by_side
from tests.reliability.fuzzing import expect_refusal, run_cli

REPO = Path(__file__).resolve().parents[2]


def _raised(fn) -> BaseException:
    try:
        fn()
    except Exception as exc:  # noqa: BLE001 - the test inspects whatever was raised
        return exc
    raise AssertionError("nothing was raised")


def test_domain_errors_are_user_errors():
    for error_type in (ConfigError, CheckpointError, ImageStoreError):
        assert issubclass(error_type, UserInputError) and issubclass(error_type, ValueError)
        assert is_user_error(error_type("bad thing in x.json"))


def test_deliberate_raise_in_our_code_is_a_user_error_but_a_library_error_is_not():
    ours = _raised(lambda: compose_side_by_side([]))  # `raise ValueError(...)` in tagavlm_plugin
    assert type(ours) is ValueError and is_user_error(ours)
    library = _raised(lambda: json.loads("{"))  # raised inside the json module
    assert isinstance(library, ValueError) and not is_user_error(library)
    numpy_error = _raised(lambda: np.zeros(-1))  # raised by a C extension: innermost frame is this test
    assert isinstance(numpy_error, ValueError) and not is_user_error(numpy_error)
    assert not is_user_error(_raised(lambda: {}["key"]))


def test_os_refusal_for_a_named_file_is_a_user_error_naming_it(tmp_path):
    refusal = PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(tmp_path / "out"))
    assert is_user_error(refusal)
    assert user_message(refusal) == f"{tmp_path / 'out'}: {os.strerror(errno.EACCES)}"
    assert not is_user_error(OSError("no errno, no file: raised by some library"))


def test_user_error_is_one_line_with_exit_2(tmp_path):
    stderr = expect_refusal(["eval", "--config", str(tmp_path / "missing.yaml")], names=["missing.yaml"])
    assert len(stderr.strip().splitlines()) == 1


def test_unexpected_exception_prints_the_traceback_and_asks_for_a_report(monkeypatch):
    def broken_discovery():
        return json.loads("{")  # a library error our code did not translate: a bug

    monkeypatch.setattr(list_adapters, "discover_adapters", broken_discovery)
    run = run_cli(["list-adapters"])
    assert run.returncode == EXIT_BUG
    assert "Traceback (most recent call last)" in run.stderr
    assert "JSONDecodeError" in run.stderr
    assert run.stderr.strip().splitlines()[-1] == BUG_REPORT_LINE.format(command="list-adapters")


def test_stdout_closed_early_exits_quietly():
    """``tagavlm list-adapters | head -c 0``: the reader is gone before the first write."""
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen([sys.executable, "-m", "harness_adapters.cli", "list-adapters"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader goes away before the command writes anything
    stderr = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=120) == EXIT_BROKEN_PIPE, stderr
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr and "Exception ignored" not in stderr


@pytest.mark.parametrize("argv", [["plot", "--help"], ["convert", "--help"], ["decisions", "--help"]])
def test_help_still_exits_0(argv):
    assert run_cli(argv).returncode == 0
