"""The fused numba kernel (``backend="numba"``) against the torch path, the reference of the renderer.

Both compute the same float32 arithmetic; the torch path reaches the texel coordinate through
``grid_sample``'s normalised atlas coordinates, the kernel directly, so the last bits of the
coordinate differ and a filtered value that lies within ~1e-4 of a rounding boundary may round the
other way. Measured (this file's cases): never more than 1/255, on <= 0.1 % of the channel values
(checker strip 0.09 %, smooth strip 0.003 %, uniform-noise textures <= 0.1 %); the bounds below pin that.
"""
from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from tagavlm_plugin import skybox_renderer
from tagavlm_plugin.skybox_renderer import (
    BACKENDS,
    Camera,
    CubeTexture,
    SkyboxRenderer,
    cube_face_directions,
    numba_kernel,
)

pytestmark = pytest.mark.skipif(numba_kernel() is None, reason="numba is not installed (the 'render' extra)")

REF_SUBDIR = "mattersim_render_ref"
REF_VIEWPOINT = "17DRP5sb8fy_d65b6505904448d1940e679c9a098047"
MAX_DIFF = 1
"""Largest per-channel difference fast vs torch (out of 255): a rounding tie broken the other way."""
MAX_DIFFERING_FRACTION = 0.002
"""Largest fraction of channel values that differ at all (measured <= 0.001)."""
CAMERA = Camera(width=96, height=72)


def _compare(fast: np.ndarray, slow: np.ndarray, what: str) -> None:
    diff = np.abs(fast.astype(np.int16) - slow.astype(np.int16))
    assert fast.shape == slow.shape and fast.dtype == slow.dtype == np.uint8, what
    assert diff.max() <= MAX_DIFF, f"{what}: fast and torch paths differ by {diff.max()}"
    assert (diff > 0).mean() <= MAX_DIFFERING_FRACTION, f"{what}: {(diff > 0).mean():.4%} of values differ"


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


@pytest.mark.parametrize("variant", ("smooth", "checker"))
def test_fast_equals_torch_on_the_reference_strips(data_dir: Path, variant: str) -> None:
    folder = data_dir / REF_SUBDIR / REF_VIEWPOINT
    if not folder.is_dir():
        pytest.skip(f"MatterSim render reference not found at {folder} (part of the data TAGAVLM_DATA_DIR names)")
    pose = json.loads((folder / "meta.json").read_text())["pose_row_major_4x4"]
    with Image.open(folder / f"input_{variant}_decoded.png") as img:
        texture = CubeTexture.from_strip(np.asarray(img.convert("RGB")))
    fast = SkyboxRenderer(backend="numba").render_discrete(texture, pose).numpy()
    slow = SkyboxRenderer(backend="torch").render_discrete(texture, pose).numpy()
    _compare(fast, slow, variant)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("face", (16, 64))
def test_fast_equals_torch_on_random_poses_and_noise(seed: int, face: int) -> None:
    """Uniform noise is the worst case (largest texel gradients); random poses, headings, elevations."""
    rng = np.random.default_rng(seed)
    texture = CubeTexture.from_strip(rng.integers(0, 256, (face, 6 * face, 3), dtype=np.uint8))
    pose = _random_rotation(rng)
    headings, elevations = list(rng.uniform(-4.0, 4.0, 8)), list(rng.uniform(-1.5, 1.5, 8))
    fast = SkyboxRenderer(CAMERA, backend="numba").render(texture, pose, headings, elevations).numpy()
    slow = SkyboxRenderer(CAMERA, backend="torch").render(texture, pose, headings, elevations).numpy()
    _compare(fast, slow, f"seed {seed}, face {face}")


def test_fast_keeps_faces_apart_and_picks_the_torch_face_on_ties() -> None:
    """Constant faces: every pixel is exactly its face's colour (no seam blending), as in the torch path,
    including the views whose centre column/row lies on a cube edge (the X-then-Y tie rule)."""
    faces = [np.full((8, 8, 3), 40 * k + 10, dtype=np.uint8) for k in range(6)]
    texture = CubeTexture.from_faces(faces)
    headings = [0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4]
    elevations = [0.0, np.pi / 4, -np.pi / 4, 0.0]
    odd = Camera(width=33, height=25)  # odd sizes: the centre pixel's ray is the look direction itself
    fast = SkyboxRenderer(odd, backend="numba").render(texture, np.eye(3), headings, elevations).numpy()
    slow = SkyboxRenderer(odd, backend="torch").render(texture, np.eye(3), headings, elevations).numpy()
    assert np.array_equal(fast, slow)


def test_auto_picks_numba_on_cpu_and_torch_for_float_textures() -> None:
    renderer = SkyboxRenderer(CAMERA)
    assert renderer.backend == "numba" and SkyboxRenderer(CAMERA, backend="torch").backend == "torch"
    field = CubeTexture.from_faces(list(cube_face_directions(8).astype(np.float32)))
    sampled = renderer.sample(field, np.eye(3), [0.5], [0.2])  # float fields: torch, unrounded
    assert sampled.dtype == torch.float32 and sampled.shape == (1, CAMERA.height, CAMERA.width, 3)
    # A float texture renders through torch under auto, and is refused by an explicit numba backend.
    expected = SkyboxRenderer(CAMERA, backend="torch").render(field, np.eye(3), [0.5], [0.2])
    assert torch.equal(renderer.render(field, np.eye(3), [0.5], [0.2]), expected)
    with pytest.raises(ValueError, match="3-channel uint8"):
        SkyboxRenderer(CAMERA, backend="numba").render(field, np.eye(3), [0.5], [0.2])


def test_fast_texture_skips_the_float_atlas() -> None:
    texture = CubeTexture.from_strip(np.zeros((8, 48, 3), dtype=np.uint8))
    SkyboxRenderer(CAMERA, backend="numba").render_discrete(texture, np.eye(3), [0])
    assert texture._atlas is None  # the numba path reads the padded uint8 faces only
    torch_texture = CubeTexture.from_strip(np.zeros((8, 48, 3), dtype=np.uint8))
    SkyboxRenderer(CAMERA, backend="torch").render_discrete(torch_texture, np.eye(3), [0])
    assert torch_texture._atlas is not None and torch_texture._padded is not None  # CPU atlas: from the padding


def test_torch_fallback_when_numba_is_missing(monkeypatch) -> None:
    monkeypatch.setattr(skybox_renderer, "_KERNEL", None)
    monkeypatch.setattr(skybox_renderer, "_KERNEL_ERROR", "ModuleNotFoundError: No module named 'numba'")
    assert SkyboxRenderer(CAMERA).backend == "torch"
    with pytest.raises(ValueError, match=r"needs numba .*No module named 'numba'"):
        SkyboxRenderer(CAMERA, backend="numba")


def test_backend_choices_are_checked() -> None:
    assert BACKENDS == ("auto", "numba", "torch")
    with pytest.raises(ValueError, match="backend must be one of"):
        SkyboxRenderer(CAMERA, backend="opengl")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="runs on CPU"):
        SkyboxRenderer(CAMERA, device="cuda", backend="numba")
    with pytest.raises(ValueError, match="finite"):
        SkyboxRenderer(CAMERA, backend="numba").render_discrete(
            CubeTexture.from_strip(np.zeros((8, 48, 3), dtype=np.uint8)), np.full((3, 3), np.nan), [0])


def test_threads_sharing_a_renderer_get_the_serial_result() -> None:
    """Launches from several threads at once are serialised (numba's workqueue layer would abort)."""
    rng = np.random.default_rng(7)
    texture = CubeTexture.from_strip(rng.integers(0, 256, (16, 96, 3), dtype=np.uint8))
    renderer = SkyboxRenderer(CAMERA, backend="numba")
    expected = renderer.render_discrete(texture, np.eye(3)).numpy()
    results: list[np.ndarray] = []
    threads = [threading.Thread(target=lambda: results.append(renderer.render_discrete(texture, np.eye(3)).numpy()))
               for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(results) == 4 and all(np.array_equal(r, expected) for r in results)
