"""Skybox renderer throughput: one viewpoint's 36 discrete views, per stage, CPU (and CUDA when present).

Run from the repository root::

    .venv/bin/python benchmarks/rendering.py              # 640x480, the simulator's camera
    .venv/bin/python benchmarks/rendering.py --quick      # 160x120, one timed run: seconds (CI smoke run)
    .venv/bin/python benchmarks/rendering.py --skybox path/to/{vp}_skybox_small.jpg --threads 2

Stages of one viewpoint, as ``tagavlm render-views`` and the ``skybox_render`` store run them:

* ``decode``: the ``_skybox_small.jpg`` strip (six 512-px faces, JPEG quality 95) to a uint8 array (PIL);
* ``texture``: the face atlas (``CubeTexture.from_strip``, includes the copy to the device);
* ``sampling``: the 36 views (``SkyboxRenderer.render_discrete``; on CUDA synchronised, copy back included);
* ``encode``: the 36 views as JPEG quality 95 (the folder layout; the HDF5 layout skips it).

The reference is MatterSim itself: a warm 36-view sweep with OSMesa on 2 CPU cores takes about
``SIMULATOR_SWEEP_S`` (issue 17); the targets are to match it on CPU (decode + texture + sampling)
and to beat it 10x on a GPU. Without ``--skybox`` the strip is synthetic (smooth gradients plus
noise, so the JPEG is as costly to decode as a real one). Times are the minimum over ``--repeats``
runs after a warm-up (the machine may be shared; the load average is printed). Prints; never asserts.
"""
from __future__ import annotations

import argparse
import io
import os
import sys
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
    write_strip_jpeg,
)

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


def run_device(device: str, data: bytes, camera: Camera, repeats: int) -> dict[str, Timing]:
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    renderer = SkyboxRenderer(camera, device=device)
    t_decode, strip = best_time(lambda: decode(data), repeats, sync)
    t_texture, texture = best_time(lambda: CubeTexture.from_strip(strip, device), repeats, sync)
    t_sampling, views = best_time(lambda: renderer.render_discrete(texture, POSE).cpu().numpy(), repeats, sync)
    t_encode, _ = best_time(lambda: encode_all(views), max(1, repeats // 2), sync)
    return {"decode": t_decode, "texture": t_texture, "sampling": t_sampling, "encode": t_encode}


def report(device: str, times: dict[str, Timing], camera: Camera, target_s: float) -> None:
    print(f"\n{device}: one viewpoint, {NUM_VIEWS} views at {camera.width}x{camera.height}")
    print(f"  {'stage':<10} {'wall s/vp':>10} {'views/s':>9} {'cpu s/vp':>9}")
    for stage, t in times.items():
        print(f"  {stage:<10} {t.wall:>10.4f} {NUM_VIEWS / t.wall:>9.1f} {t.cpu:>9.4f}")
    render = sum(times[k].wall for k in ("decode", "texture", "sampling"))
    render_cpu = sum(times[k].cpu for k in ("decode", "texture", "sampling"))
    print(f"  decode+texture+sampling: {render:.4f} s/viewpoint wall ({NUM_VIEWS / render:.1f} views/s), "
          f"{render_cpu:.4f} s CPU; with encode {render + times['encode'].wall:.4f} s wall")
    if (camera.width, camera.height) == FULL_SIZE:
        verdict = "meets" if render <= target_s else "misses"
        print(f"  target {target_s:.3f} s/viewpoint: {verdict} it (wall {render / target_s:.2f}x the target; "
              f"MatterSim OSMesa 2 cores = {SIMULATOR_SWEEP_S} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="160x120, one timed run (a smoke run in seconds)")
    parser.add_argument("--skybox", type=Path, default=None, help="a real {vp}_skybox_small.jpg (default: synthetic)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2: the target's cores)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per stage (minimum reported)")
    parser.add_argument("--no-cuda", action="store_true", help="skip the CUDA run even when a GPU is present")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    width, height = QUICK_SIZE if args.quick else FULL_SIZE
    camera = Camera(width=width, height=height)
    repeats = 1 if args.quick else args.repeats
    data = args.skybox.read_bytes() if args.skybox else synthetic_strip_jpeg(Path(os.environ.get("TMPDIR", "/tmp")))
    print(f"skybox renderer benchmark: {'--skybox ' + str(args.skybox) if args.skybox else 'synthetic strip'} "
          f"({len(data) / 1024:.0f} KiB JPEG), torch {torch.__version__}, {args.threads} CPU threads, "
          f"load average {os.getloadavg()[0]:.1f} (1 min), min of {repeats} runs")
    report("cpu", run_device("cpu", data, camera, repeats), camera, SIMULATOR_SWEEP_S)
    if torch.cuda.is_available() and not args.no_cuda:
        name = torch.cuda.get_device_name(0)
        report(f"cuda ({name})", run_device("cuda", data, camera, repeats), camera,
               SIMULATOR_SWEEP_S / GPU_TARGET_SPEEDUP)
    else:
        print("\ncuda: not available (no GPU run)")


if __name__ == "__main__":
    main()
