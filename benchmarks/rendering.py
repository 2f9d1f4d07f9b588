"""Skybox renderer throughput: one viewpoint's 36 discrete views, per stage and backend, CPU (and CUDA when present).

Run from the repository root::

    .venv/bin/python benchmarks/rendering.py              # 640x480, the simulator's camera
    .venv/bin/python benchmarks/rendering.py --quick      # 160x120, one timed run: seconds (CI smoke run)
    .venv/bin/python benchmarks/rendering.py --skybox path/to/{vp}_skybox_small.jpg --threads 2
    .venv/bin/python benchmarks/rendering.py --no-compile-check  # skip the cold-JIT subprocess runs

Stages of one viewpoint, as ``tagavlm render-views`` and the ``skybox_render`` store run them:

* ``decode``: the ``_skybox_small.jpg`` strip (six 512-px faces, JPEG quality 95) to a uint8 array (PIL);
* ``texture``: the cube texture (``CubeTexture.from_strip``) with the backend's padded form: the padded
  uint8 faces (numba) or the float atlas on the device (torch);
* ``sampling``: the 36 views (``SkyboxRenderer.render_discrete``; on CUDA synchronised, copy back included);
* ``encode``: the 36 views as JPEG quality 95 (the folder layout; the HDF5 layout skips it).

Then ``tagavlm render-views`` itself, end to end (file read, decode, render, encode or HDF5 write),
on a temporary folder laid out as the Matterport download: ``--bulk`` viewpoints of one scan (the
same strip, each with its own pose), HDF5 and JPEG-folder layouts, 1, 2 and as many worker processes
as cores (at most 8), in
seconds per viewpoint and the projected time for all ``ALL_VIEWPOINTS`` viewpoints of the graphs
(``--device cuda`` too when a GPU is present).

CPU runs both backends side by side (``torch``: elementwise passes + ``grid_sample``; ``numba``: the
fused kernel, when numba is installed). The numba kernel is compiled on a process's first call, or
loaded from numba's on-disk cache: the in-process first call is printed, and (full runs) two fresh
subprocesses sharing an empty ``NUMBA_CACHE_DIR`` measure the cold compile and the cached load.

The reference is MatterSim itself: a warm 36-view sweep with OSMesa on 2 CPU cores takes about
``SIMULATOR_SWEEP_S`` (issue 17); the targets are to match it on CPU (decode + texture + sampling)
and to beat it 10x on a GPU. Without ``--skybox`` the strip is synthetic (smooth gradients plus
noise, so the JPEG is as costly to decode as a real one). Times are the minimum over ``--repeats``
runs after a warm-up (the machine may be shared; the load average is printed). Prints; never asserts.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tagavlm_plugin.constants import NUM_VIEWS  # noqa: E402
from tagavlm_plugin.skybox_renderer import (  # noqa: E402
    SMALL_FACE_SIZE,
    Camera,
    CubeTexture,
    SkyboxRenderer,
    faces_to_strip,
    numba_kernel,
    write_strip_jpeg,
)

ALL_VIEWPOINTS = 10_567
"""Included viewpoints of the 90 Matterport3D connectivity graphs (what a full ``render-views`` run renders)."""
SIMULATOR_SWEEP_S = 0.15
"""MatterSim (OSMesa, 2 CPU cores), warm 36-view sweep at 640x480 (issue 17)."""
GPU_TARGET_SPEEDUP = 10.0
FULL_SIZE = (640, 480)
QUICK_SIZE = (160, 120)
VIEW_JPEG_QUALITY = 95
POSE = [-0.0461464, 0.0448728, 0.997926, 0.0, -0.998849, -0.0152176, -0.0455047, 0.0,
        0.013144, -0.998877, 0.045523, 0.0, 0.0, 0.0, 0.0, 1.0]
"""A real Matterport pose (17DRP5sb8fy, the reference viewpoint), translation zeroed."""


def synthetic_strip_jpeg(tmp: Path, seed: int = 0) -> bytes:
    """A 3072x512 strip of smooth gradients plus noise, written as MatterSim's downsize script does."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0.0, 1.0, SMALL_FACE_SIZE)
    faces = []
    for k in range(6):
        u, v = np.meshgrid(ramp, ramp)
        base = np.stack([u, v, np.full_like(u, k / 5.0)], axis=-1) * 200.0
        faces.append(np.clip(base + rng.normal(0.0, 20.0, base.shape), 0, 255).astype(np.uint8))
    path = tmp / "bench_skybox_small.jpg"
    write_strip_jpeg(faces_to_strip(faces), path)
    data = path.read_bytes()
    path.unlink()
    return data


def best_time(fn: Callable[[], object], repeats: int, sync: Callable[[], None]) -> tuple[Timing, object]:
    """Minimum wall and process CPU time over ``repeats`` runs after one warm-up; (timing, last result)."""
    result = fn()
    sync()
    wall = cpu = float("inf")
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = fn()
        sync()
        wall = min(wall, time.perf_counter() - start)
        cpu = min(cpu, time.process_time() - start_cpu)
    return Timing(wall, cpu), result


@dataclass(frozen=True)
class Timing:
    """Wall seconds, and process CPU seconds (all threads): on a shared machine the CPU time divided by
    the threads is what the wall time would be on idle cores."""

    wall: float
    cpu: float


def decode(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("RGB"))


def encode_all(views: np.ndarray) -> int:
    total = 0
    for view in views:
        buffer = io.BytesIO()
        Image.fromarray(view).save(buffer, format="JPEG", quality=VIEW_JPEG_QUALITY)
        total += buffer.tell()
    return total


def run_backend(device: str, backend: str, data: bytes, camera: Camera, repeats: int) -> dict[str, Timing]:
    """Per-stage times of one viewpoint; the warm-up of ``sampling`` is the first call (``first call``)."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    renderer = SkyboxRenderer(camera, device=device, backend=backend)  # type: ignore[arg-type]

    def texture_stage() -> CubeTexture:
        texture = CubeTexture.from_strip(strip, device)
        # Each path's padded form is made on first use and is part of its per-viewpoint cost.
        texture.atlas if backend == "torch" else texture.padded  # noqa: B018
        return texture

    t_decode, strip = best_time(lambda: decode(data), repeats, sync)
    t_texture, texture = best_time(texture_stage, repeats, sync)
    start, start_cpu = time.perf_counter(), time.process_time()
    renderer.render_discrete(texture, POSE)
    sync()
    t_first = Timing(time.perf_counter() - start, time.process_time() - start_cpu)
    t_sampling, views = best_time(lambda: renderer.render_discrete(texture, POSE).cpu().numpy(), repeats, sync)
    t_encode, _ = best_time(lambda: encode_all(views), max(1, repeats // 2), sync)
    return {"decode": t_decode, "texture": t_texture, "sampling": t_sampling, "encode": t_encode,
            "first call": t_first}


RENDER_STAGES = ("decode", "texture", "sampling")
"""The stages the target counts (a viewpoint's views as arrays, as the HDF5 layout and the store use them)."""


def report(device: str, runs: dict[str, dict[str, Timing]], camera: Camera, target_s: float) -> None:
    """One table: a column pair (wall, CPU seconds per viewpoint) per backend, stages as rows."""
    print(f"\n{device}: one viewpoint, {NUM_VIEWS} views at {camera.width}x{camera.height}")
    names = list(runs)
    print(f"  {'stage':<26}" + "".join(f" {name + ' wall':>13} {'cpu':>8}" for name in names))
    stages = list(next(iter(runs.values())))
    totals = {name: (sum(runs[name][k].wall for k in RENDER_STAGES), sum(runs[name][k].cpu for k in RENDER_STAGES))
              for name in names}
    for stage in stages:
        label = "sampling first call (JIT)" if stage == "first call" else stage
        print(f"  {label:<26}" + "".join(f" {runs[n][stage].wall:>13.4f} {runs[n][stage].cpu:>8.4f}" for n in names))
    print(f"  {'decode+texture+sampling':<26}" + "".join(f" {totals[n][0]:>13.4f} {totals[n][1]:>8.4f}" for n in names))
    for name in names:
        wall, cpu = totals[name]
        verdict = "meets" if wall <= target_s else "misses"
        line = (f"  {name}: {NUM_VIEWS / runs[name]['sampling'].wall:.1f} views/s sampling, "
                f"{NUM_VIEWS / wall:.1f} views/s decode+texture+sampling")
        if (camera.width, camera.height) == FULL_SIZE:
            line += (f"; target {target_s:.3f} s/viewpoint: {verdict} it on wall ({wall / target_s:.2f}x), "
                     f"CPU/threads {cpu / torch.get_num_threads():.4f} s")
        print(line)
    if "torch" in runs and len(names) > 1:
        base = runs["torch"]["sampling"]
        for name in names[1:]:
            fast = runs[name]["sampling"]
            print(f"  sampling speed-up {name} / torch: {base.wall / fast.wall:.1f}x wall, "
                  f"{base.cpu / fast.cpu:.1f}x CPU")
    if (camera.width, camera.height) == FULL_SIZE:
        print(f"  (MatterSim OSMesa, 2 cores: {SIMULATOR_SWEEP_S} s per viewpoint)")


COMPILE_PROBE = """
import sys, time
sys.path.insert(0, {root!r})
import numpy as np
from tagavlm_plugin.skybox_renderer import Camera, CubeTexture, SkyboxRenderer
texture = CubeTexture.from_strip(np.zeros((8, 48, 3), dtype=np.uint8))
renderer = SkyboxRenderer(Camera(width=8, height=6), backend="numba")
start = time.perf_counter()
renderer.render_discrete(texture, np.eye(3), [0])
print(time.perf_counter() - start)
"""
"""A fresh process's first numba render (a tiny one: the time is the compile or the cache load)."""


def compile_times() -> tuple[float, float]:
    """(cold compile, load from numba's cache) seconds of the kernel, two fresh processes, one empty cache."""
    root = str(Path(__file__).resolve().parents[1])
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        times = [float(subprocess.run([sys.executable, "-c", COMPILE_PROBE.format(root=root)], env=env, check=True,
                                      capture_output=True, text=True).stdout.split()[-1]) for _ in range(2)]
    return times[0], times[1]


def bulk_folder(tmp: Path, data: bytes, viewpoints: int) -> tuple[Path, Path]:
    """``tmp/scans/{scan}/matterport_skybox_images/{vp}_skybox_small.jpg`` and ``tmp/data/connectivity``."""
    scan = "benchScan"
    strips = tmp / "scans" / scan / "matterport_skybox_images"
    strips.mkdir(parents=True)
    (tmp / "data" / "connectivity").mkdir(parents=True)
    rng = np.random.default_rng(0)
    items = []
    for k in range(viewpoints):
        vp = f"vp{k:04d}"
        (strips / f"{vp}_skybox_small.jpg").write_bytes(data)
        angle = rng.uniform(0.0, 2.0 * np.pi)
        pose = np.eye(4)
        pose[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
        items.append({"image_id": vp, "pose": pose.ravel().tolist(), "included": True})
    (tmp / "data" / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(items))
    (tmp / "data" / "connectivity" / "scans.txt").write_text(scan + "\n")
    return tmp / "scans", tmp / "data"


def bulk_runs(data: bytes, viewpoints: int, size: str, workers: list[int], devices: list[str]) -> None:
    """Time ``tagavlm render-views`` as a user starts it (a fresh process) per device, layout and workers.

    Each configuration runs twice, on 1 viewpoint and on all ``viewpoints``: the difference over
    ``viewpoints - 1`` is the steady cost per viewpoint, the rest the process's start-up (imports,
    the worker pool, the kernel's cache load).
    """
    print(f"\nrender-views end to end: {viewpoints} viewpoints at {size}, a fresh process per run, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"  {'device':<7} {'layout':<11} {'workers':>7} {'start-up s':>11} {'s/viewpoint':>12} "
          f"{'all ' + format(ALL_VIEWPOINTS, ',') + ' viewpoints':>23}")
    with tempfile.TemporaryDirectory(prefix="render-bench-") as folder:
        tmp = Path(folder)
        skyboxes, data_dir = bulk_folder(tmp, data, viewpoints)
        root = Path(__file__).resolve().parents[1]

        def run(device: str, output: Path, count: int, only: list[str] | None) -> float:
            command = [sys.executable, "-m", "harness_adapters.cli", "render-views", "--skyboxes", str(skyboxes),
                       "--data-dir", str(data_dir), "--output", str(output), "--size", size, "--workers", str(count),
                       "--device", device, "--no-progress"] + (["--viewpoints", *only] if only else [])
            start = time.perf_counter()
            subprocess.run(command, check=True, capture_output=True, text=True, cwd=root)
            wall = time.perf_counter() - start
            shutil.rmtree(output) if output.is_dir() else output.unlink()
            return wall

        for device in devices:
            for layout, name in (("hdf5", "views.h5"), ("jpg folder", "views")):
                for count in workers:
                    one = run(device, tmp / f"one-{name}", count, ["vp0000"])
                    full = run(device, tmp / name, count, None)
                    per = (full - one) / max(1, viewpoints - 1)
                    print(f"  {device:<7} {layout:<11} {count:>7} {one - per:>11.2f} {per:>12.4f} "
                          f"{per * ALL_VIEWPOINTS / 3600:>21.2f} h")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="160x120, one timed run (a smoke run in seconds)")
    parser.add_argument("--skybox", type=Path, default=None, help="a real {vp}_skybox_small.jpg (default: synthetic)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2: the target's cores)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per stage (minimum reported)")
    parser.add_argument("--bulk", type=int, default=None,
                        help="viewpoints of the render-views run (default 24; 2 with --quick; 0 skips it)")
    parser.add_argument("--no-cuda", action="store_true", help="skip the CUDA run even when a GPU is present")
    parser.add_argument("--no-compile-check", action="store_true",
                        help="skip the two subprocesses that time the numba kernel's cold compile and cached load")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    width, height = QUICK_SIZE if args.quick else FULL_SIZE
    camera = Camera(width=width, height=height)
    repeats = 1 if args.quick else args.repeats
    data = args.skybox.read_bytes() if args.skybox else synthetic_strip_jpeg(Path(os.environ.get("TMPDIR", "/tmp")))
    print(f"skybox renderer benchmark: {'--skybox ' + str(args.skybox) if args.skybox else 'synthetic strip'} "
          f"({len(data) / 1024:.0f} KiB JPEG), torch {torch.__version__}, {args.threads} CPU threads, "
          f"load average {os.getloadavg()[0]:.1f} (1 min), min of {repeats} runs")
    backends = ["torch"] + (["numba"] if numba_kernel() is not None else [])
    runs = {backend: run_backend("cpu", backend, data, camera, repeats) for backend in backends}
    report("cpu", runs, camera, SIMULATOR_SWEEP_S)
    if numba_kernel() is None:
        print("  numba: not installed (pip install 'tagavlm-plugin[render]'), torch only")
    elif not args.quick and not args.no_compile_check:
        cold, cached = compile_times()
        print(f"  numba kernel, fresh process: {cold:.2f} s cold compile, {cached:.2f} s load from its cache "
              f"(paid once per process; the cache makes it once per install)")
    if torch.cuda.is_available() and not args.no_cuda:
        name = torch.cuda.get_device_name(0)
        report(f"cuda ({name})", {"torch": run_backend("cuda", "torch", data, camera, repeats)}, camera,
               SIMULATOR_SWEEP_S / GPU_TARGET_SPEEDUP)
    else:
        print("\ncuda: not available (no GPU run)")
    bulk = args.bulk if args.bulk is not None else (2 if args.quick else 24)
    if bulk > 0:
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() and not args.no_cuda else [])
        workers = [1] if args.quick else sorted({1, 2, min(8, os.cpu_count() or 1)})
        bulk_runs(data, bulk, f"{width}x{height}", workers, devices)


if __name__ == "__main__":
    main()
