"""The skybox renderer against the real simulator's output and against first-principles geometry.

* Reference: ``mattersim_render_ref/`` holds what MatterSim (OSMesa) rendered for one real viewpoint
  and two synthetic strips; every one of its 36 discrete and 6 free views must match (>= 99.9 % of
  pixels within 2/255 on every channel, mean absolute error <= 0.1).
* Analytic: a cube whose texels hold their own direction; the centre pixel of every view looks
  along the camera's heading/elevation, image up is world up, image right is the camera's right,
  and rotating the pose rotates the views.
* Harness: a candidate's ``pointId`` view (built-in harness, real connectivity) shows the candidate
  within half a view of the centre.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from tagavlm_plugin.constants import NUM_VIEWS
from tagavlm_plugin.skybox_renderer import (
    Camera,
    CubeTexture,
    SkyboxRenderer,
    cube_face_directions,
    cube_to_world,
    device_atlas,
    discrete_view_angles,
    downsize_face,
    eye_rays,
    faces_to_strip,
    look_direction,
    numba_kernel,
    pose_rotation,
)

REF_SUBDIR = "mattersim_render_ref"
REF_VIEWPOINT = "17DRP5sb8fy_d65b6505904448d1940e679c9a098047"
REF_VARIANTS = ("smooth", "checker")
WITHIN_TOLERANCE = 2
"""Per-channel tolerance of the reference check (out of 255)."""
MIN_FRACTION_WITHIN = 0.999
MAX_MEAN_ABS_ERROR = 0.1
LOOK_TOLERANCE_DEG = 0.5
HALF_VIEW_DEG = 15.0
"""Half the 30 degree spacing of the discrete views."""
SMALL_CAMERA = Camera(width=64, height=48)
"""An even-sized camera (the centre lies between four pixels, as at 640x480), cheap to render."""
DIRECTION_FACE = 128


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def direction_texture() -> CubeTexture:
    return CubeTexture.from_faces(list(cube_face_directions(DIRECTION_FACE).astype(np.float32)))


def _world_directions(renderer: SkyboxRenderer, texture: CubeTexture, rotation: np.ndarray,
                      headings: list[float], elevations: list[float]) -> np.ndarray:
    """(N, H, W, 3) world direction each pixel shows (sampled cube direction mapped by -R)."""
    cube = renderer.sample(texture, rotation, headings, elevations).double().numpy()
    return cube_to_world(cube.reshape(-1, 3), rotation).reshape(cube.shape)


def _centre(image: np.ndarray) -> np.ndarray:
    """Mean of the four pixels around the centre of an even-sized (..., H, W, 3) image."""
    h, w = image.shape[-3:-1]
    return image[..., h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1, :].mean(axis=(-3, -2))


# ----------------------------------------------------------------------------- reference


def _ref_dir(data_dir: Path) -> Path:
    folder = data_dir / REF_SUBDIR / REF_VIEWPOINT
    if not (folder / "meta.json").is_file():
        pytest.skip(f"MatterSim render reference not found at {folder} (part of the data TAGAVLM_DATA_DIR names)")
    return folder


def _read_rgb(path: Path) -> np.ndarray:
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


@pytest.mark.parametrize("backend", ("torch", "numba"))
@pytest.mark.parametrize("variant", REF_VARIANTS)
def test_matches_mattersim_reference(data_dir: Path, variant: str, backend: str) -> None:
    if backend == "numba" and numba_kernel() is None:
        pytest.skip("numba is not installed (the 'render' extra): only the torch path is checked")
    folder = _ref_dir(data_dir)
    meta = json.loads((folder / "meta.json").read_text())
    assert tuple(meta["camera"]["setCameraResolution"]) == (640, 480)
    camera = Camera(width=640, height=480, vfov=meta["camera"]["setCameraVFOV_rad"])
    renders = meta["renders"]["discrete"][variant] + meta["renders"]["free"][variant]
    assert len(renders) == NUM_VIEWS + 6
    for item in meta["renders"]["discrete"][variant]:  # our discrete-view angles are MatterSim's
        heading, elevation = discrete_view_angles(item["viewIndex"])
        assert heading == pytest.approx(item["heading"]) and elevation == pytest.approx(item["elevation"])
    texture = CubeTexture.from_strip(_read_rgb(folder / f"input_{variant}_decoded.png"))
    views = SkyboxRenderer(camera, backend=backend).render(
        texture, meta["pose_row_major_4x4"], [r["heading"] for r in renders], [r["elevation"] for r in renders]).numpy()
    for image, item in zip(views, renders):
        diff = np.abs(image.astype(np.int16) - _read_rgb(folder / item["file"]).astype(np.int16))
        within = (diff <= WITHIN_TOLERANCE).all(axis=-1).mean()
        assert within >= MIN_FRACTION_WITHIN, f"{item['file']}: only {within:.5%} of pixels within 2/255"
        assert diff.mean() <= MAX_MEAN_ABS_ERROR, f"{item['file']}: mean absolute error {diff.mean():.3f}"


def test_reference_smooth_strip_is_the_direction_field(data_dir: Path) -> None:
    """The strip layout and face table: the reference's smooth strip encodes cube_face_directions."""
    strip = _read_rgb(_ref_dir(data_dir) / "input_smooth_src.png").astype(np.float64)
    size = strip.shape[0]
    expected = faces_to_strip(list(np.round(127.5 * (1.0 + cube_face_directions(size)))))
    assert np.abs(strip - expected).max() <= 1.0


# ----------------------------------------------------------------------------- analytic


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_centre_pixel_looks_along_heading_and_elevation(direction_texture: CubeTexture, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rotation = np.eye(3) if seed == 0 else _random_rotation(rng)
    renderer = SkyboxRenderer(SMALL_CAMERA)
    angles = [discrete_view_angles(i) for i in range(NUM_VIEWS)]
    angles += [(float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(-0.9, 0.9))) for _ in range(12)]
    headings, elevations = [a[0] for a in angles], [a[1] for a in angles]
    world = _world_directions(renderer, direction_texture, rotation, headings, elevations)
    looks = np.stack([look_direction(h, e) for h, e in angles])
    errors = _angle_deg(_centre(world), looks)
    assert errors.max() < LOOK_TOLERANCE_DEG, f"centre pixel off the look direction by {errors.max():.3f} deg"


def test_image_up_is_world_up_and_right_is_right(direction_texture: CubeTexture) -> None:
    renderer = SkyboxRenderer(SMALL_CAMERA)
    rotation = _random_rotation(np.random.default_rng(7))
    angles = [discrete_view_angles(i) for i in range(NUM_VIEWS)]
    world = _world_directions(renderer, direction_texture, rotation, [a[0] for a in angles], [a[1] for a in angles])
    mid_row, mid_col = SMALL_CAMERA.height // 2, SMALL_CAMERA.width // 2
    for (heading, elevation), image in zip(angles, world):
        up = np.array([-math.sin(heading) * math.sin(elevation), -math.cos(heading) * math.sin(elevation),
                       math.cos(elevation)])  # camera up in the world
        right = np.array([math.cos(heading), -math.sin(heading), 0.0])
        top, bottom = image[0, mid_col], image[-1, mid_col]
        left, right_px = image[mid_row, 0], image[mid_row, -1]
        assert top[2] > bottom[2], "image row 0 must look higher (world +z) than the last row"
        assert np.dot(top - bottom, up) > 0 and abs(np.dot(top - bottom, right)) < 1e-2
        assert np.dot(right_px - left, right) > 0, "the image's right edge must be the camera's right"
        # The vertical field of view: 60 degrees between the outer edges, a pixel less between the centres.
        edge = (1.0 - 1.0 / SMALL_CAMERA.height) * math.tan(SMALL_CAMERA.vfov / 2.0)
        assert _angle_deg(top, bottom) == pytest.approx(math.degrees(2.0 * math.atan(edge)), abs=0.1)


def test_pose_rotation_rotates_the_views() -> None:
    """Turning the viewpoint's pose by 30 degrees about world z turns every view one heading step."""
    rng = np.random.default_rng(3)
    texture = CubeTexture.from_faces([rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in range(6)])
    renderer = SkyboxRenderer(SMALL_CAMERA)
    rotation = _random_rotation(rng)
    step = discrete_view_angles(1)[0]
    base = renderer.render_discrete(texture, rotation).numpy().astype(np.int16)
    turned_pose = _rot_z(step) @ rotation  # the world turned counter-clockwise = heading -30 degrees
    turned = renderer.render_discrete(texture, turned_pose).numpy().astype(np.int16)
    for index in range(NUM_VIEWS):
        row, col = divmod(index, 12)
        shifted = turned[12 * row + (col - 1) % 12]
        assert np.abs(shifted - base[index]).max() <= 1, f"view {index} did not follow the pose rotation"
    assert np.abs(turned - base).mean() > 10, "a pose rotation must change the views"


def test_render_rounds_the_float_sample() -> None:
    rng = np.random.default_rng(4)
    strip = rng.integers(0, 256, (16, 96, 3), dtype=np.uint8)
    texture = CubeTexture.from_strip(strip)
    renderer = SkyboxRenderer(SMALL_CAMERA, backend="torch")  # the fast path: test_rendering_fast.py
    headings, elevations = [0.3, 2.0, -1.0], [0.1, -0.6, 0.5]
    expected = renderer.sample(texture, np.eye(3), headings, elevations).round().to(torch.uint8)
    assert torch.equal(renderer.render(texture, np.eye(3), headings, elevations), expected)


def test_constant_faces_do_not_bleed_across_seams() -> None:
    """No seamless filtering: a pixel on face k has exactly face k's colour, even at the seams."""
    faces = [np.full((8, 8, 3), 40 * k + 10, dtype=np.uint8) for k in range(6)]
    texture = CubeTexture.from_faces(faces)
    renderer = SkyboxRenderer(SMALL_CAMERA)
    views = renderer.render_discrete(texture, np.eye(3)).numpy()
    assert set(np.unique(views)) <= {40 * k + 10 for k in range(6)}
    assert len(set(np.unique(views))) == 6


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_accelerator_atlas_equals_the_host_atlas(dtype) -> None:
    """On a GPU the faces are padded on the device (``device_atlas``): the same atlas as the host's, texel for texel.

    Run here on CPU tensors (the same torch ops), with and without a CUDA device; the padded faces
    the numba kernel reads hold the same texels too.
    """
    rng = np.random.default_rng(6)
    faces = [(rng.integers(0, 256, (7, 7, 3)) if dtype == np.uint8 else rng.random((7, 7, 3))).astype(dtype)
             for _ in range(6)]
    texture = CubeTexture.from_faces(faces)
    host = texture.atlas
    assert host.shape == (1, 3, 6 * 9, 9) and host.dtype == torch.float32 and host.is_contiguous()
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        built = device_atlas(texture.faces, device)
        assert built.is_contiguous() and torch.equal(built.cpu(), host), device
    padded = texture.padded
    assert padded.shape == (6, 9, 9, 3) and (padded[:, 1:-1, 1:-1] == np.stack(faces)).all()
    assert torch.equal(torch.from_numpy(padded).permute(3, 0, 1, 2).reshape(1, 3, 54, 9).float(), host)
    assert (padded[:, 0, 1:-1] == padded[:, 1, 1:-1]).all() and (padded[:, :, 0] == padded[:, :, 1]).all()


def test_cube_texture_refuses_a_bad_face_stack() -> None:
    with pytest.raises(ValueError, match=r"\(6, S, S, C\)"):
        CubeTexture(np.zeros((5, 4, 4, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"\(6, S, S, C\)"):
        CubeTexture(np.zeros((6, 4, 5, 3), dtype=np.uint8))


def test_eye_rays_row_zero_is_the_window_bottom() -> None:
    rays = eye_rays(Camera(width=4, height=2))
    assert rays[0, 0, 1] < 0 < rays[1, 0, 1] and rays[0, 0, 0] < 0 < rays[0, -1, 0]
    assert (rays[..., 2] == -1).all()


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="six|6 square faces"):
        CubeTexture.from_strip(np.zeros((8, 40, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="pose"):
        pose_rotation([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="view_index"):
        discrete_view_angles(NUM_VIEWS)
    with pytest.raises(ValueError, match="vfov"):
        Camera(vfov=4.0)
    with pytest.raises(ValueError, match="multiple of"):
        downsize_face(np.zeros((100, 100, 3), dtype=np.uint8), 64)


def test_downsize_face_rounds_as_opencv_inter_area() -> None:
    """OpenCV's INTER_AREA at an integer factor: k = 2 rounds ties up, other k round float32 sum/k² half to even."""
    tie = np.array([[[0], [1]], [[1], [0]]], dtype=np.uint8).repeat(3, axis=-1)  # sum 2 -> (2 + 2) >> 2 = 1
    assert downsize_face(tie, 1).tolist() == [[[1, 1, 1]]]
    rng = np.random.default_rng(5)
    big = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    small = downsize_face(big, 4)
    block = big[:2, :2].astype(int).sum(axis=(0, 1))
    assert small[0, 0].tolist() == ((block + 2) // 4).tolist()
    # k = 4: 16 texels summing to 8 (a tie at 0.5) -> 0 (even), to 24 (1.5) -> 2, to 40 (2.5) -> 2; k = 3: 4.5 / 9 -> 0
    for total, expected in ((8, 0), (24, 2), (40, 2), (56, 4)):
        face = np.zeros((4, 4, 3), dtype=np.uint8)
        face.reshape(-1, 3)[:total // 8] = 8
        assert downsize_face(face, 1)[0, 0].tolist() == [expected] * 3, total
    face = np.zeros((3, 3, 3), dtype=np.uint8)
    face[0, 0] = 40  # 40 / 9 = 4.44 -> 4
    face[1, 1] = 5   # 45 / 9 = 5 exactly
    assert downsize_face(face, 1)[0, 0].tolist() == [5, 5, 5]
    face[1, 1] = 0
    assert downsize_face(face, 1)[0, 0].tolist() == [4, 4, 4]
