"""``tagavlm render-views`` (HDF5 and folder layouts, resume after SIGKILL) and ``tagavlm downsize-skybox``."""
from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import pytest
from PIL import Image

from harness_adapters.cli import main
from tagavlm_plugin.image_stores import HDF5ViewStore
from tagavlm_plugin.skybox_renderer import (
    SKYBOX_SUBDIR,
    Camera,
    CubeTexture,
    SkyboxRenderer,
    faces_to_strip,
    load_sami_faces,
    load_skybox_strip,
    sami_face_paths,
    small_strip_path,
    write_strip_jpeg,
)
from tests.reliability.fuzzing import expect_refusal

REPO_ROOT = Path(__file__).resolve().parents[2]
SCAN = "scanR"
FACE = 32
N_VIEWPOINTS = 3
SIZE = "48x36"
KILL_VIEWPOINTS = 8
KILL_SIZE = "160x120"
"""Big enough that a run takes seconds, so the kill lands mid-run."""
POLL_S = 0.02
RUN_TIMEOUT_S = 600


def _rotation(angle: float, tilt: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    ct, st = math.cos(tilt), math.sin(tilt)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])
    return rz @ rx


def _make_data(root: Path, n_viewpoints: int, seed: int = 0) -> tuple[Path, Path, list[dict]]:
    """A Matterport-layout skybox folder and a connectivity folder for one scan (one excluded viewpoint)."""
    skyboxes, data = root / "scans", root / "data"
    (skyboxes / SCAN / SKYBOX_SUBDIR).mkdir(parents=True)
    (data / "connectivity").mkdir(parents=True)
    rng = np.random.default_rng(seed)
    items = []
    for k in range(n_viewpoints + 1):
        vp = f"vp{k:02d}"
        pose = np.eye(4)
        pose[:3, :3] = _rotation(rng.uniform(0, 2 * math.pi), rng.uniform(-0.05, 0.05))
        pose[:3, 3] = rng.uniform(-5, 5, 3)
        included = k < n_viewpoints
        items.append({"image_id": vp, "pose": pose.ravel().tolist(), "included": included})
        if included:
            faces = [rng.integers(0, 256, (FACE, FACE, 3), dtype=np.uint8) for _ in range(6)]
            write_strip_jpeg(faces_to_strip(faces), small_strip_path(skyboxes, SCAN, vp))
    (data / "connectivity" / f"{SCAN}_connectivity.json").write_text(json.dumps(items))
    (data / "connectivity" / "scans.txt").write_text(SCAN + "\n")
    return skyboxes, data, items[:n_viewpoints]


@pytest.fixture()
def small_data(tmp_path: Path) -> tuple[Path, Path, list[dict]]:
    return _make_data(tmp_path, N_VIEWPOINTS)


def _expected(skyboxes: Path, item: dict, size: str = SIZE) -> np.ndarray:
    width, height = (int(v) for v in size.split("x"))
    texture = CubeTexture.from_strip(load_skybox_strip(small_strip_path(skyboxes, SCAN, item["image_id"])))
    return SkyboxRenderer(Camera(width=width, height=height)).render_discrete(texture, item["pose"]).numpy()


def _render_views(skyboxes: Path, data: Path, output: Path, *extra: str) -> list[str]:
    return ["render-views", "--skyboxes", str(skyboxes), "--data-dir", str(data), "--output", str(output),
            "--size", SIZE, "--no-progress", *extra]


def _digests(path: Path) -> dict[str, str]:
    """SHA-256 of a file (key ``.``) or of every file under a folder (keys relative to it)."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {str(f.relative_to(path)) if f != path else ".": hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


def test_folder_layout_holds_the_rendered_views(small_data, tmp_path, capsys) -> None:
    skyboxes, data, items = small_data
    out = tmp_path / "views"
    assert main(_render_views(skyboxes, data, out, "--image-format", "png")) == 0
    printed = capsys.readouterr().out
    assert f"{N_VIEWPOINTS} viewpoints in 1 scans x 36 views = {36 * N_VIEWPOINTS} images at 48x36" in printed
    assert sorted(p.name for p in (out / SCAN).iterdir()) == [item["image_id"] for item in items]
    for item in items:
        expected = _expected(skyboxes, item)
        for index in (0, 13, 35):
            with Image.open(out / SCAN / item["image_id"] / f"{index}.png") as img:
                assert np.array_equal(np.asarray(img), expected[index])
    assert len(list((out / SCAN / items[0]["image_id"]).iterdir())) == 36
    # Run again: nothing left to do, nothing rewritten.
    before = _digests(out)
    assert main(_render_views(skyboxes, data, out, "--image-format", "png")) == 0
    assert f"rendered 0 viewpoints ({N_VIEWPOINTS} already done)" in capsys.readouterr().out
    assert _digests(out) == before


def test_hdf5_layout_and_channel_order(small_data, tmp_path) -> None:
    skyboxes, data, items = small_data
    rgb_file, bgr_file = tmp_path / "rgb.h5", tmp_path / "bgr.h5"
    assert main(_render_views(skyboxes, data, rgb_file)) == 0
    assert main(_render_views(skyboxes, data, bgr_file, "--channel-order", "bgr", "--viewpoints",
                              items[1]["image_id"])) == 0
    with h5py.File(rgb_file, "r") as handle:
        assert sorted(handle.keys()) == [f"{SCAN}_{item['image_id']}" for item in items]
        assert handle.attrs["channel_order"] == "rgb"
        for item in items:
            assert np.array_equal(handle[f"{SCAN}_{item['image_id']}"][()], _expected(skyboxes, item))
    with h5py.File(bgr_file, "r") as handle:
        assert list(handle.keys()) == [f"{SCAN}_{items[1]['image_id']}"] and handle.attrs["channel_order"] == "bgr"
    # HDF5ViewStore reads the file's channel_order attribute: true colours from both files with "rgb",
    # BGR (what the authors' checkpoint saw) from both with "bgr-as-stored".
    expected = _expected(skyboxes, items[1])[20]
    for path in (rgb_file, bgr_file):
        for order, want in (("rgb", expected), ("bgr-as-stored", expected[..., ::-1])):
            store = HDF5ViewStore(path, channel_order=order)
            assert np.array_equal(store.view_array(SCAN, items[1]["image_id"], 20), want), (path.name, order)
            store.close()
    assert not list(tmp_path.glob("*.partial*")), "the partial file and its record are gone after a finished run"


def test_two_workers_write_what_one_does(small_data, tmp_path) -> None:
    skyboxes, data, _ = small_data
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(_render_views(skyboxes, data, one)) == 0
    assert main(_render_views(skyboxes, data, two, "--workers", "2")) == 0
    assert _digests(one) == _digests(two)


def _killed_run(argv: list[str], done: Callable[[], bool]) -> None:
    """Start ``tagavlm ARGV`` in a subprocess and SIGKILL it once ``done()`` says work has been written."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "harness_adapters.cli", *argv], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not done() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(POLL_S)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, f"the run ended before the kill: {proc.stderr.read().decode()[-500:]}"


@pytest.mark.parametrize("layout", ["hdf5", "folder"])
def test_killed_run_resumes_byte_identical(tmp_path, layout) -> None:
    skyboxes, data, items = _make_data(tmp_path, KILL_VIEWPOINTS, seed=1)
    reference = tmp_path / ("reference.h5" if layout == "hdf5" else "reference")
    resumed = tmp_path / ("resumed.h5" if layout == "hdf5" else "resumed")

    def argv(out: Path) -> list[str]:
        return [*_render_views(skyboxes, data, out), "--size", KILL_SIZE]

    assert main(argv(reference)) == 0
    if layout == "hdf5":
        record = tmp_path / "resumed.h5.partial.progress"
        _killed_run(argv(resumed), lambda: record.is_file() and len(record.read_text().split()) >= 1)
        assert not resumed.exists() and len(record.read_text().split()) < KILL_VIEWPOINTS
    else:
        first = resumed / SCAN / items[0]["image_id"]
        _killed_run(argv(resumed), lambda: first.is_dir() and len(list(first.glob("*.jpg"))) >= 36)
        finished = [d for d in (resumed / SCAN).iterdir() if len(list(d.glob("*.jpg"))) == 36]
        assert len(finished) < KILL_VIEWPOINTS
    assert main(argv(resumed)) == 0
    assert _digests(resumed) == _digests(reference), "the resumed run must end byte-identical"
    assert not [p for p in tmp_path.rglob("*.tmp")]


def test_downsize_skybox_makes_the_strip(tmp_path, capsys) -> None:
    root = tmp_path / "scans"
    (root / SCAN / SKYBOX_SUBDIR).mkdir(parents=True)
    ramp = np.linspace(0, 255, 1024)
    for k, path in enumerate(sami_face_paths(root, SCAN, "vpA")):
        r, g = np.meshgrid(ramp, ramp[::-1])
        Image.fromarray(np.stack([r, g, np.full_like(r, 40 * k)], -1).astype(np.uint8)).save(path, quality=95)
    assert main(["downsize-skybox", "--skyboxes", str(root), "--no-progress"]) == 0
    assert "1 viewpoints in 1 scans to write" in capsys.readouterr().out
    strip = load_skybox_strip(small_strip_path(root, SCAN, "vpA"))
    assert strip.shape == (512, 6 * 512, 3)
    expected = faces_to_strip(load_sami_faces(root, SCAN, "vpA")).astype(np.int16)
    assert np.abs(strip.astype(np.int16) - expected).mean() < 1.0  # JPEG quality 95 of the exact resize
    before = small_strip_path(root, SCAN, "vpA").read_bytes()
    assert main(["downsize-skybox", "--skyboxes", str(root), "--no-progress"]) == 0
    assert "0 viewpoints" in capsys.readouterr().out
    assert main(["downsize-skybox", "--skyboxes", str(root), "--no-progress", "--force"]) == 0
    assert small_strip_path(root, SCAN, "vpA").read_bytes() == before  # deterministic
    sami_face_paths(root, SCAN, "vpA")[3].unlink()
    expect_refusal(["downsize-skybox", "--skyboxes", str(root), "--force"], names=["vpA_skybox3_sami.jpg"],
                   protect=[root])


def test_bad_inputs_are_refused_cleanly(small_data, tmp_path) -> None:
    skyboxes, data, items = small_data
    out = tmp_path / "out.h5"
    expect_refusal(_render_views(skyboxes, data, out, "--size", "64by48"), names=["--size"], protect=[data])
    expect_refusal(_render_views(skyboxes, data, out, "--scans", "nope"), names=["nope_connectivity.json"],
                   protect=[data])
    expect_refusal(_render_views(skyboxes, data, out, "--viewpoints", "vpXX"), names=["vpXX"], protect=[data])
    small_strip_path(skyboxes, SCAN, items[2]["image_id"]).unlink()
    expect_refusal(_render_views(skyboxes, data, out), names=[f"{items[2]['image_id']}_skybox_small.jpg"],
                   protect=[data, skyboxes])
    assert not out.exists() and not list(tmp_path.glob("out.h5*"))
    corrupt = small_strip_path(skyboxes, SCAN, items[1]["image_id"])
    corrupt.write_bytes(corrupt.read_bytes()[:200])  # a truncated JPEG: named, not a PIL traceback
    expect_refusal(_render_views(skyboxes, data, tmp_path / "views", "--viewpoints", items[1]["image_id"]),
                   names=[corrupt.name], protect=[data, skyboxes])
    out.write_bytes(b"finished")
    expect_refusal(_render_views(skyboxes, data, out, "--viewpoints", items[0]["image_id"]), names=["out.h5"],
                   protect=[out])
