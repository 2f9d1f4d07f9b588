"""The CLI's error contract: a user error is one line and exit 2, anything else a traceback (a bug).

Also: a reader that closes stdout early (``tagavlm ... | head``) ends the command quietly, and
``tagavlm plot`` draws a handful of maps by default, refuses an impossible ``--output`` before
drawing, and shows its progress bar only on a terminal.
"""
from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harness_adapters.analysis import plotting
from harness_adapters.cli import BUG_REPORT_LINE, EXIT_BROKEN_PIPE, EXIT_BUG, list_adapters
from harness_adapters.cli.plot import DEFAULT_PLOT_EPISODES
from harness_adapters.synthetic import WorldConfig, generate_world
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


def test_deliberate_raise_is_read_from_the_bytecode_so_installs_without_sources_work():
    """Code of our package whose source file is absent (a .pyc-only or zipped install): a `raise`
    statement, single- or multi-line, bare or chained, is still deliberate; a failing lookup is not."""
    source = (
        "def single(): raise ValueError('bad --flag value')\n"
        "def multi():\n    raise LookupError(\n        'no such scan'\n    )\n"
        "def chained():\n    try:\n        {}['k']\n    except KeyError as exc:\n"
        "        raise ValueError('bad key') from exc\n"
        "def bare():\n    try:\n        raise TypeError('bad type')\n    except TypeError:\n        raise\n"
        "def lookup(): return {}['missing']\n"
        "def call(): return int('x')\n"
    )
    namespace: dict = {}
    exec(compile(source, str(REPO / "tagavlm_plugin" / "_no_such_source.py"), "exec"), namespace)
    for name in ("single", "multi", "chained", "bare"):
        assert is_user_error(_raised(namespace[name])), name
    for name in ("lookup", "call"):
        assert not is_user_error(_raised(namespace[name])), name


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


# --- tagavlm plot: default episode count, --episodes all, destination, progress bar -------------------

PLOT_WORLD = WorldConfig(seed=3, seen_houses=1, unseen_houses=1, train_paths_per_house=3, val_paths_per_house=1)


@pytest.fixture(scope="module")
def plot_inputs(tmp_path_factory):
    """A synthetic world without pictures and a results file with one record per instruction."""
    root = tmp_path_factory.mktemp("plot")
    world = root / "world"
    generate_world(world, PLOT_WORLD, images=False)
    items = json.loads((world / "r2r" / "R2R_train.json").read_text())
    records = [{"instr_id": f"{it['path_id']}_{k}", "scan": it["scan"], "trajectory": [[vp] for vp in it["path"]],
                "metrics": {"success": 1.0, "nav_error": 0.0}}
               for it in items for k in range(len(it["instructions"]))]
    assert len(records) > DEFAULT_PLOT_EPISODES + 1
    results = root / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in records))
    return world, results, len(records)


@pytest.fixture
def quick_maps(monkeypatch):
    """Drawing is not what these tests check: an empty file per map keeps them fast."""
    def touch(episode, out_path, dpi=plotting.DEFAULT_DPI):
        Path(out_path).parent.mkdir(parents=True, exist_ok=True)
        Path(out_path).write_bytes(b"")
        return Path(out_path)

    monkeypatch.setattr(plotting, "plot_episode_map", touch)


def test_plot_draws_a_handful_by_default_and_every_episode_with_all(plot_inputs, quick_maps, tmp_path):
    world, results, total = plot_inputs
    base = ["plot", "--results", results, "--data-dir", world, "--split", "train", "--no-progress"]
    run = run_cli(base + ["--output", tmp_path / "default"])
    assert run.returncode == 0, run.stderr
    assert len(list((tmp_path / "default").iterdir())) == DEFAULT_PLOT_EPISODES
    assert f"(the first {DEFAULT_PLOT_EPISODES}; --episodes all draws every episode)" in run.stdout
    run = run_cli(base + ["--output", tmp_path / "all", "--episodes", "all"])
    assert run.returncode == 0, run.stderr
    assert len(list((tmp_path / "all").iterdir())) == total and "--episodes all" not in run.stdout
    assert run_cli(base + ["--output", tmp_path / "two", "--episodes", "2"]).returncode == 0
    assert len(list((tmp_path / "two").iterdir())) == 2


@pytest.mark.parametrize("value", ["0", "-3", "many"])
def test_plot_episodes_must_be_a_count_or_all(plot_inputs, tmp_path, value):
    world, results, _ = plot_inputs
    expect_refusal(["plot", "--results", results, "--data-dir", world, "--output", tmp_path / "maps",
                    "--episodes", value], names=["--episodes", "'all'"], protect=[results])


def test_plot_refuses_an_output_that_is_or_lies_under_a_file(plot_inputs, tmp_path):
    world, results, _ = plot_inputs
    blocker = tmp_path / "maps.png"
    blocker.write_bytes(b"not a folder")
    for output in (blocker, blocker / "sub"):
        expect_refusal(["plot", "--results", results, "--data-dir", world, "--output", output],
                       names=[str(output), "is a file"] if output == blocker else [str(output), "lies under"],
                       protect=[results, blocker])


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_plot_refuses_a_read_only_output(plot_inputs, tmp_path):
    world, results, _ = plot_inputs
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        expect_refusal(["plot", "--results", results, "--data-dir", world, "--output", locked / "maps"],
                       names=[str(locked), "cannot create files"], protect=[results])
    finally:
        locked.chmod(0o755)


def test_plot_refuses_an_output_the_os_will_not_create(plot_inputs):
    world, results, _ = plot_inputs
    system = Path("/sys")  # sysfs: no new entries, not even for root
    if not system.is_dir():
        pytest.skip("no /sys")
    expect_refusal(["plot", "--results", results, "--data-dir", world, "--output", system / "tagavlm_maps"],
                   names=[str(system / "tagavlm_maps"), "cannot create files"], protect=[results])


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("stream, shown", [(_Terminal, True), (io.StringIO, False)])
def test_progress_bar_only_on_a_terminal(plot_inputs, quick_maps, tmp_path, stream, shown):
    world, results, _ = plot_inputs
    err = stream()
    with contextlib.redirect_stderr(err):
        plotting.plot_results(results, world, tmp_path / "maps", episodes=3, split="train", progress=True)
    assert ("episode maps" in err.getvalue()) is shown
    assert "3/3" in err.getvalue() if shown else err.getvalue() == ""
