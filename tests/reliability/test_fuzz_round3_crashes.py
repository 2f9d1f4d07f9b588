"""Bad input, round 3 (issue 27): inputs that crashed (tracebacks), hung or printed many lines are
each one clean one-line refusal.

- worker processes (``render-views`` / ``downsize-skybox --workers 2``): the same refusal as one worker;
- a full disk (a fake ``write`` raising ``ENOSPC``) in eval, the HDF5 layout and the folder layout:
  one line naming the file, nothing half-written kept as whole, and the rerun ends byte-identical;
- render-views: a second process on the same ``OUT`` (the lock), a damaged ``.partial`` (rebuilt with a
  message), bad poses, an absurd ``--size``;
- compare: ``run.json`` that is not an object, non-UTF-8 results, JSON nested 100,000 deep,
  ``--resamples 100000000``;
- deep YAML / JSON; ``WORLD_SIZE=2 RANK=1`` without the rendezvous variables;
- hangs: a YAML alias bomb (``--config`` and ``--set``), ``--set agent_options.note=/usr`` (refused
  before anything is hashed; only the agent's ``Path`` options are fingerprinted), a checkpoint config
  with absurd sizes (shapes compared before the model is allocated);
- a malicious pickle ``.bin``: one line (the file, why, convert to safetensors), the payload never runs.

Hang-prone cases run in a subprocess with a timeout (:func:`round3.refuse_in_subprocess`), so a
regression fails instead of stalling CI; the rest run in this process.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import pickle
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from harness_adapters.builtin import evaluate
from harness_adapters.builtin.agents import register_agent
from harness_adapters.builtin.connectivity import is_safe_id
from harness_adapters.builtin.run_folder import LOCK_FILENAME, lock_file
from harness_adapters.cli.render import LOCK_SUFFIX
from tagavlm_plugin.skybox_renderer import SKYBOX_SUBDIR, small_strip_path, write_strip_jpeg
from tests.adapters.builtin_world import write_world
from tests.adapters.test_render_views import SCAN, SIZE, _digests, _make_data
from tests.reliability.fuzzing import run_cli
from tests.reliability.hypothesis_profile import fuzz_settings
from tests.reliability.round3 import refuse, refuse_in_subprocess

SPLIT = "val_tiny"
DEEP = 100_000
"""Nesting depth of the deep-JSON/YAML cases (the issue's)."""
BILLION_LAUGHS = "\n".join(
    ["a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    + [f"{chr(98 + k)}: &{chr(98 + k)} [{', '.join([f'*{chr(97 + k)}'] * 9)}]" for k in range(8)]
) + "\n"
"""Nine levels of nine aliases: 9^9 (~387 million) values once expanded, in nine lines."""


def _eval(world: Path, out: Path, *extra: object, agent: str = "random") -> list[str]:
    return ["eval", "--agent", agent, "--split", SPLIT, "--data-dir", str(world), "--output", str(out),
            "--no-progress", *map(str, extra)]


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return write_world(tmp_path_factory.mktemp("r3world") / "data", n_paths=4)


@pytest.fixture()
def world(pristine, tmp_path) -> Path:
    shutil.copytree(pristine, tmp_path / "data")
    return tmp_path / "data"


def _render(skyboxes: Path, data: Path, out: Path, *extra: str) -> list[str]:
    return ["render-views", "--skyboxes", skyboxes, "--data-dir", data, "--output", out, "--size", SIZE,
            "--no-progress", *extra]


# --------------------------------------------------------------------------- worker processes
def test_a_worker_process_error_is_the_same_one_line_refusal_as_with_one_worker(tmp_path):
    skyboxes, data, items = _make_data(tmp_path / "in", 2)
    bad = small_strip_path(skyboxes, SCAN, items[1]["image_id"])
    write_strip_jpeg(np.zeros((32, 100, 3), dtype=np.uint8), bad)  # not six square faces: a deliberate ValueError
    one = refuse(_render(skyboxes, data, tmp_path / "one"), names=["skybox strip must be"], protect=[skyboxes, data])
    two = refuse(_render(skyboxes, data, tmp_path / "two", "--workers", "2"), names=["skybox strip must be"],
                 protect=[skyboxes, data])
    assert one.replace("one", "") == two.replace("two", "")


def test_downsize_skybox_worker_error_is_a_one_line_refusal(tmp_path):
    root = tmp_path / "scans"
    folder = root / SCAN / SKYBOX_SUBDIR
    folder.mkdir(parents=True)
    from PIL import Image

    for vp in ("vpA", "vpB"):
        for k in range(6):
            shape = (384, 512, 3) if (vp, k) == ("vpB", 2) else (512, 512, 3)  # vpB's face 2 is not square
            Image.fromarray(np.full(shape, 40 * k, dtype=np.uint8)).save(folder / f"{vp}_skybox{k}_sami.jpg")
    for workers in ("1", "2"):
        refuse(["downsize-skybox", "--skyboxes", root, "--workers", workers, "--no-progress"],
               names=["skybox face is 512x384"], protect=[folder / f"vpB_skybox{k}_sami.jpg" for k in range(6)])
    assert not list(root.rglob("*.tmp"))


# --------------------------------------------------------------------------- a full disk
def _enospc_after(monkeypatch, target_suffix: str, writes_allowed: int, partial_bytes: int = 7) -> None:
    """``os.write`` to a file whose name ends with ``target_suffix`` fails with ENOSPC after
    ``writes_allowed`` writes, having written ``partial_bytes`` of the failing one (a torn line)."""
    real_write = os.write
    count = {"n": 0}

    def fake_write(fd, data):
        try:
            name = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            name = ""
        if name.endswith(target_suffix):
            count["n"] += 1
            if count["n"] > writes_allowed:
                real_write(fd, bytes(data[:partial_bytes]))
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", fake_write)


class _FailingFile:
    """A file object whose ``write`` puts ``keep`` bytes on disk and then fails with ENOSPC."""

    def __init__(self, handle, keep: int) -> None:
        self._handle, self._keep = handle, keep

    def write(self, data):
        self._handle.write(bytes(data)[:self._keep])
        self._handle.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._handle, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._handle.close()


def _enospc_on_open(monkeypatch, suffix: str, opens_allowed: int, keep: int = 100) -> None:
    """Files opened for writing whose name ends with ``suffix`` fail on ``write`` after ``opens_allowed`` opens."""
    real_open = Path.open
    count = {"n": 0}

    def fake_open(self, mode="r", *args, **kwargs):
        handle = real_open(self, mode, *args, **kwargs)
        if self.name.endswith(suffix) and ("w" in mode or "a" in mode):
            count["n"] += 1
            if count["n"] > opens_allowed:
                return _FailingFile(handle, keep)
        return handle

    monkeypatch.setattr(Path, "open", fake_open)


def test_eval_on_a_full_disk_names_the_results_file_and_resumes_byte_identical(world, tmp_path, monkeypatch):
    reference = tmp_path / "reference"
    assert run_cli(_eval(world, reference)).returncode == 0
    out = tmp_path / "full"
    with monkeypatch.context() as patch:
        _enospc_after(patch, "results.jsonl", writes_allowed=3)
        err = refuse(_eval(world, out), names=["results.jsonl", "No space left on device", "free some space"],
                     protect=[world])
    assert not (out / "metrics.json").exists()
    assert not (out / "results.jsonl").read_bytes().endswith(b"\n")  # the torn line is still there...
    assert "Traceback" not in err
    assert run_cli(_eval(world, out)).returncode == 0  # ...and the rerun drops it and reruns its episode
    for name in ("results.jsonl", "metrics.json", f"submit_{SPLIT}.json"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name


def test_eval_full_disk_on_metrics_json_keeps_nothing_half_written(world, tmp_path, monkeypatch):
    out = tmp_path / "out"
    _enospc_on_open(monkeypatch, "metrics.json.tmp", opens_allowed=0, keep=5)
    refuse(_eval(world, out), names=["metrics.json", "No space left"], protect=[world])
    assert not (out / "metrics.json").exists() and not list(out.glob("*.tmp"))


def test_render_views_hdf5_full_disk_resumes_byte_identical(tmp_path, monkeypatch):
    skyboxes, data, _ = _make_data(tmp_path / "in", 3)
    reference, out = tmp_path / "reference.h5", tmp_path / "out.h5"
    assert run_cli(_render(skyboxes, data, reference)).returncode == 0
    real = h5py.Dataset.write_direct
    calls = {"n": 0}

    def fake_write_direct(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "Can't write data (file write failed: errno = 28, error message = "
                                        "'No space left on device')")
        return real(self, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(h5py.Dataset, "write_direct", fake_write_direct)
        refuse(_render(skyboxes, data, out), names=["out.h5.partial", "free some space"], protect=[skyboxes, data])
    record = tmp_path / "out.h5.partial.progress"
    assert len(record.read_text().split()) == 1 and not out.exists()  # only the viewpoint written whole
    assert run_cli(_render(skyboxes, data, out)).returncode == 0
    assert _digests(out) == _digests(reference)
    assert not (tmp_path / f"out.h5{LOCK_SUFFIX}").exists()


def test_render_views_folder_full_disk_names_the_view_and_leaves_no_tmp(tmp_path, monkeypatch):
    skyboxes, data, _ = _make_data(tmp_path / "in", 2)
    reference, out = tmp_path / "reference", tmp_path / "out"
    assert run_cli(_render(skyboxes, data, reference)).returncode == 0
    with monkeypatch.context() as patch:
        _enospc_on_open(patch, ".jpg.tmp", opens_allowed=40)  # fails in the second viewpoint
        refuse(_render(skyboxes, data, out), names=[".jpg", "No space left"], protect=[skyboxes, data])
    assert not list(out.rglob("*.tmp"))
    assert run_cli(_render(skyboxes, data, out)).returncode == 0
    assert _digests(out) == _digests(reference)


# --------------------------------------------------------------------------- render-views: lock, partial, poses, size
@pytest.mark.parametrize("layout", ["out.h5", "views"])
def test_a_second_render_views_into_the_same_output_is_refused_by_the_lock(tmp_path, layout):
    skyboxes, data, _ = _make_data(tmp_path / "in", 1)
    out = tmp_path / layout
    lock_path = out.with_name(out.name + LOCK_SUFFIX) if layout.endswith(".h5") else out / LOCK_FILENAME
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    fd = lock_file(lock_path, "render-views")  # another process's run, as far as the command can tell
    try:
        refuse(_render(skyboxes, data, out), names=[str(out), "in use by another tagavlm process",
                                                     f"PID {os.getpid()}"], protect=[skyboxes, data])
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
    assert run_cli(_render(skyboxes, data, out)).returncode == 0


def test_a_damaged_partial_file_is_rebuilt_with_a_message(tmp_path, capsys):
    skyboxes, data, _ = _make_data(tmp_path / "in", 2)
    reference, out = tmp_path / "reference.h5", tmp_path / "out.h5"
    assert run_cli(_render(skyboxes, data, reference)).returncode == 0
    for damage in (b"", b"\x89HDF\r\n\x1a\n" + b"\0" * 40, reference.read_bytes()[:5000]):
        out.unlink(missing_ok=True)
        (tmp_path / "out.h5.partial").write_bytes(damage)
        (tmp_path / "out.h5.partial.progress").write_text("scanR_vp00\n")
        run = run_cli(_render(skyboxes, data, out))
        assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
        assert "out.h5.partial is damaged" in run.stderr and "starting it again" in run.stderr
        assert _digests(out) == _digests(reference)


BAD_POSES = [None, "identity", 3, [1.0] * 15, [1.0] * 17, ["1"] * 16, [float("nan")] + [0.0] * 15, [True] * 16,
             {"a": 1}, [[1.0] * 4] * 4]


@fuzz_settings(10)
@given(pose=st.sampled_from(BAD_POSES), k=st.integers(0, 1))
def test_render_views_bad_poses_are_refused_naming_the_viewpoint(tmp_path_factory, pose, k):
    root = tmp_path_factory.mktemp("pose")
    skyboxes, data, _ = _make_data(root / "in", 2)
    conn = data / "connectivity" / f"{SCAN}_connectivity.json"
    rows = json.loads(conn.read_text())
    rows[k]["pose"] = pose
    conn.write_text(json.dumps(rows))
    refuse(_render(skyboxes, data, root / "out"), names=[conn.name, rows[k]["image_id"], "'pose'"]
           if isinstance(pose, list) and len(pose) == 16 else [conn.name, rows[k]["image_id"]], protect=[root])


@pytest.mark.parametrize("size", ["20000x20000", "100000x10", "4097x1", "3000x3000"])
def test_an_absurd_view_size_is_refused_with_the_reason(tmp_path, size):
    skyboxes, data, _ = _make_data(tmp_path / "in", 1)
    refuse([*_render(skyboxes, data, tmp_path / "out"), "--size", size], names=["--size", size, "GiB"],
           protect=[tmp_path])
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- compare robustness
@pytest.fixture(scope="module")
def run_folder(pristine, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("r3run") / "random"
    assert run_cli(_eval(pristine, out)).returncode == 0
    return out


def _copy_run(run_folder: Path, dst: Path) -> Path:
    shutil.copytree(run_folder, dst)
    return dst


@pytest.mark.parametrize("content", ["[]", "\"random\"", "3", "null", "[" * DEEP + "]" * DEEP])
def test_compare_refuses_a_run_json_that_is_not_an_object(run_folder, tmp_path, content):
    run = _copy_run(run_folder, tmp_path / "run")
    (run / "run.json").write_text(content)
    refuse(["compare", run], names=["run.json"], protect=[run])


def test_compare_refuses_non_utf8_and_deeply_nested_inputs(run_folder, pristine, tmp_path):
    run = _copy_run(run_folder, tmp_path / "latin1")
    (run / "results.jsonl").write_bytes((run / "results.jsonl").read_bytes() + "é\n".encode("latin-1"))
    refuse(["compare", run], names=["results.jsonl", "not UTF-8"], protect=[run])
    deep = _copy_run(run_folder, tmp_path / "deep")
    with (deep / "results.jsonl").open("a") as fh:
        fh.write("[" * DEEP + "]" * DEEP + "\n")
    refuse(["compare", deep], names=["results.jsonl", "not valid JSON"], protect=[deep])
    duet = tmp_path / f"detail_{SPLIT}.json"
    duet.write_text("[" * DEEP + "]" * DEEP)
    refuse(["compare", run_folder, duet, "--data-dir", pristine], names=[duet.name, "nested too deeply"],
           protect=[duet])
    entry = tmp_path / f"submit_{SPLIT}.json"
    entry.write_text(json.dumps([{"instr_id": "0_0", "trajectory": "g00"}]))
    refuse(["compare", run_folder, entry, "--data-dir", pristine], names=[entry.name, "trajectory"], protect=[entry])


@pytest.mark.parametrize("resamples", ["100000000", "0", "-5", "1000001"])
def test_compare_bounds_the_resamples(run_folder, resamples):
    refuse(["compare", run_folder, run_folder / "results.jsonl", "--name", "a", "--name", "b", "--resamples",
            resamples], names=["--resamples", "at most" if int(resamples) > 1 else ">= 1"], protect=[run_folder])


# --------------------------------------------------------------------------- deep YAML / JSON, launcher variables
@pytest.mark.parametrize("where", ["config", "set", "annotations", "connectivity"])
def test_deeply_nested_yaml_and_json_are_one_line(world, tmp_path, where):
    nested = "[" * DEEP + "]" * DEEP
    extra: list[object] = []
    names = []
    if where == "config":
        cfg = tmp_path / "deep.yaml"
        cfg.write_text(f"agent_options:\n  x: {nested}\n")
        extra, names = ["--config", cfg], ["deep.yaml", "nested more than"]
    elif where == "set":
        extra, names = ["--set", f"agent_options.x={nested}"], ["agent_options.x", "nested more than"]
    elif where == "annotations":
        (world / "r2r" / f"R2R_{SPLIT}.json").write_text(nested)
        names = [f"R2R_{SPLIT}.json", "nested too deeply"]
    else:
        (world / "connectivity" / "grid_connectivity.json").write_text(nested)
        names = ["grid_connectivity.json", "nested too deeply"]
    refuse(_eval(world, tmp_path / "out", *extra), names=names, protect=[world])


@pytest.mark.parametrize("env", [{"WORLD_SIZE": "2", "RANK": "1"}, {"WORLD_SIZE": "2"},
                                 {"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "localhost"},
                                 {"WORLD_SIZE": "2", "RANK": "5", "MASTER_ADDR": "x", "MASTER_PORT": "1"}])
def test_a_partial_launcher_environment_is_one_line_naming_what_is_missing(world, tmp_path, monkeypatch, env):
    for name in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    missing = [n for n in ("RANK", "MASTER_ADDR", "MASTER_PORT") if n not in env]
    names = [", ".join(missing), "torchrun"] if missing else ["RANK=5", "0..1"]
    refuse(_eval(world, tmp_path / "out"), names=names, protect=[world])
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- hangs and slow refusals
@pytest.mark.parametrize("where", ["config", "set"])
def test_a_yaml_alias_bomb_is_refused_at_once(world, tmp_path, where):
    if where == "config":
        cfg = tmp_path / "bomb.yaml"
        indented = "".join(f"    {line}\n" for line in BILLION_LAUGHS.splitlines())
        cfg.write_text(f"agent: random\nagent_options:\n  bomb:\n{indented}")  # walked by the fingerprint
        extra, names = ["--config", cfg], ["bomb.yaml", "aliases are expanded"]
    else:
        flow = "{" + ", ".join(line.replace(": ", ": ", 1) for line in BILLION_LAUGHS.splitlines()) + "}"
        extra, names = ["--set", f"agent_options.bomb={flow}"], ["agent_options.bomb", "aliases are expanded"]
    refuse_in_subprocess(_eval(world, tmp_path / "out", *extra), names=names, protect=[world])


def test_an_option_naming_a_big_folder_is_refused_before_anything_is_hashed(world, tmp_path, monkeypatch):
    refuse_in_subprocess(_eval(world, tmp_path / "out", "--set", "agent_options.note=/usr"),
                         names=["agent_options.note", "unknown config key"], protect=[world])
    hashed: list[Path] = []
    monkeypatch.setattr(evaluate, "path_identity", lambda path: hashed.append(Path(path)) or "x")
    refuse(_eval(world, tmp_path / "out", "--set", "agent_options.note=/usr"), names=["agent_options.note"],
           protect=[world])
    assert hashed == []


def test_only_the_path_options_of_an_agent_enter_the_fingerprint(world, tmp_path):
    from dataclasses import dataclass

    from tagavlm_plugin.config_utils import from_dict

    @dataclass
    class Options:
        weights: Path | None = None
        note: str = ""

    def validate(cfg):
        return from_dict(Options, dict(cfg.agent_options), "agent_options")

    def factory(cfg, env):
        from harness_adapters.builtin.baselines import StopAgent

        validate(cfg)
        return StopAgent()

    register_agent("r3_paths", factory, overwrite=True, options=validate)
    weights = tmp_path / "weights.bin"
    weights.write_bytes(b"w")
    big = tmp_path / "big"
    big.mkdir()
    out = tmp_path / "out"
    assert run_cli(_eval(world, out, "--set", f"agent_options.weights={weights}", "--set",
                         f"agent_options.note={big}", agent="r3_paths")).returncode == 0
    files = json.loads((out / "run.json").read_text())["fingerprint"]["agent_files"]
    assert list(files) == ["agent_options.weights"]


def test_a_checkpoint_config_with_absurd_sizes_is_refused_before_allocating(tmp_path):
    from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
    from tagavlm_plugin.presets import tiny_config

    src = tmp_path / "ckpt"
    TagaVLMForConditionalGeneration(tiny_config()).save_pretrained(src)
    config = json.loads((src / "config.json").read_text())
    config["text_config"].update(hidden_size=1_000_000_000, intermediate_size=4_000_000)
    (src / "config.json").write_text(json.dumps(config))
    # In a subprocess with a timeout: building the model first would allocate ~6 GB for a minute.
    refuse_in_subprocess(["convert", src, tmp_path / "dst", "--no-progress"],
                         names=[str(src), "mis-shaped tensors", "1000000000"], protect=[src])
    assert not (tmp_path / "dst").exists()


# --------------------------------------------------------------------------- multi-line: a malicious pickle
class _Payload:
    """Unpickling this runs ``touch MARKER`` (what a malicious checkpoint does)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("protocol", [2, 4])
def test_a_malicious_pickle_bin_is_one_line_and_never_runs(tmp_path, protocol):
    from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
    from tagavlm_plugin.presets import tiny_config

    src = tmp_path / "ckpt"
    TagaVLMForConditionalGeneration(tiny_config()).save_pretrained(src)
    (src / "model.safetensors").unlink()
    marker = tmp_path / "pwned"
    with (src / "pytorch_model.bin").open("wb") as fh:
        pickle.dump({"model.image_newline": _Payload(marker)}, fh, protocol=protocol)
    err = refuse(["convert", src, tmp_path / "dst", "--no-progress"],
                 names=["pytorch_model.bin", "weights_only=True", "safetensors", "nothing in it was run"],
                 protect=[src])
    assert not marker.exists()
    assert "weights_only=False" not in err and "weights_only` set to `False" not in err


def test_unsafe_ids_never_pass_the_safe_id_check():
    assert not any(is_safe_id(v) for v in ("..", "../x", "a/b", "", "a b", "x\n"))
