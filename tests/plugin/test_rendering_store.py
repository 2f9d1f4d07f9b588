"""The ``skybox_render`` image store: views rendered on demand from a Matterport-layout folder."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from harness_adapters.camera_poses import ConnectivityPoses, open_image_store
from tagavlm_plugin import image_stores
from tagavlm_plugin.image_stores import ImageStoreConfig, SkyboxRenderStore
from tagavlm_plugin.skybox_renderer import (
    SKYBOX_SUBDIR,
    Camera,
    CubeTexture,
    SkyboxRenderer,
    downsize_face,
    faces_to_strip,
    load_skybox_strip,
    sami_face_paths,
    small_strip_path,
    write_strip_jpeg,
)

SCAN = "scanA"
FACE = 16
SAMI_FACE = 1024
"""Raw Matterport faces are 1024 px; the store downsizes them to 512 as ``downsize_skybox.py`` does."""
WIDTH, HEIGHT = 40, 30
ROTATED_POSE = [0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 1.5, 0.0, 0.0, 0.0, 1.0]
IDENTITY_POSE = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.5, 0.0, 0.0, 0.0, 1.0]


def _faces(seed: int, size: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(6)]


def _sami_faces(seed: int) -> list[np.ndarray]:
    """Smooth 1024-px faces (noise would make multi-MB JPEGs): a per-face gradient."""
    ramp = np.linspace(0.0, 1.0, SAMI_FACE)
    faces = []
    for k in range(6):
        r, g = np.meshgrid(ramp, ramp[::-1])
        face = np.stack([r * 255, g * 255, np.full_like(r, 40.0 * k + seed)], axis=-1)
        faces.append(face.astype(np.uint8))
    return faces


@pytest.fixture()
def scans(tmp_path: Path) -> tuple[Path, Path]:
    """vp_small: a ``_skybox_small.jpg`` strip; vp_sami: only the six 2x-size raw faces."""
    root, conn = tmp_path / "scans", tmp_path / "connectivity"
    (root / SCAN / SKYBOX_SUBDIR).mkdir(parents=True)
    conn.mkdir()
    write_strip_jpeg(faces_to_strip(_faces(0, FACE)), small_strip_path(root, SCAN, "vp_small"))
    from PIL import Image

    for face, path in zip(_sami_faces(1), sami_face_paths(root, SCAN, "vp_sami")):
        Image.fromarray(face).save(path, quality=95)
    items = [{"image_id": "vp_small", "pose": ROTATED_POSE}, {"image_id": "vp_sami", "pose": IDENTITY_POSE},
             {"image_id": "vp_none", "pose": IDENTITY_POSE}]
    (conn / f"{SCAN}_connectivity.json").write_text(json.dumps(items))
    return root, conn


def _store(scans, **kw) -> SkyboxRenderStore:
    root, conn = scans
    return open_image_store(ImageStoreConfig(kind="skybox_render", path=root, connectivity=conn, render_width=WIDTH,
                                             render_height=HEIGHT, **kw))


def test_views_are_the_renderer_output_for_both_input_kinds(scans) -> None:
    root, _ = scans
    store = _store(scans)
    renderer = SkyboxRenderer(Camera(width=WIDTH, height=HEIGHT))
    strip = load_skybox_strip(small_strip_path(root, SCAN, "vp_small"))
    expected = renderer.render_discrete(CubeTexture.from_strip(strip), ROTATED_POSE, [13, 30]).numpy()
    assert np.array_equal(np.asarray(store.view(SCAN, "vp_small", 13)), expected[0])
    assert np.array_equal(np.asarray(store.view(SCAN, "vp_small", 30)), expected[1])
    from PIL import Image

    raw = []
    for path in sami_face_paths(root, SCAN, "vp_sami"):
        with Image.open(path) as img:
            raw.append(downsize_face(np.asarray(img.convert("RGB"))))
    expected = renderer.render_discrete(CubeTexture.from_faces(raw), IDENTITY_POSE, [5]).numpy()[0]
    assert np.array_equal(np.asarray(store.view(SCAN, "vp_sami", 5)), expected)
    # The pose matters: the same texture at the identity pose gives another picture.
    other = renderer.render_discrete(CubeTexture.from_strip(strip), IDENTITY_POSE, [13]).numpy()[0]
    assert not np.array_equal(np.asarray(store.view(SCAN, "vp_small", 13)), other)


def test_channel_order_and_panoramas(scans) -> None:
    root, _ = scans
    rgb, bgr, full = _store(scans), _store(scans, channel_order="bgr-as-stored"), _store(scans, skybox_faces="all")
    swapped = np.asarray(rgb.view(SCAN, "vp_small", 7))[..., ::-1]
    assert np.array_equal(np.asarray(bgr.view(SCAN, "vp_small", 7)), swapped)
    strip = load_skybox_strip(small_strip_path(root, SCAN, "vp_small"))
    assert np.array_equal(np.asarray(rgb.panorama(SCAN, "vp_small")), strip[:, FACE:5 * FACE])
    assert np.array_equal(np.asarray(full.panorama(SCAN, "vp_small")), strip)
    assert np.asarray(bgr.panorama(SCAN, "vp_small")).tolist() == np.asarray(rgb.panorama(SCAN, "vp_small")).tolist()
    assert rgb.panorama(SCAN, "vp_sami").size == (4 * SAMI_FACE // 2, SAMI_FACE // 2)


def test_strip_wins_over_raw_faces_and_lru_holds_viewpoints(scans) -> None:
    root, _ = scans
    from PIL import Image

    for face, path in zip(_sami_faces(2), sami_face_paths(root, SCAN, "vp_small")):
        Image.fromarray(face).save(path)
    store = _store(scans, render_cache_viewpoints=1)
    strip = load_skybox_strip(small_strip_path(root, SCAN, "vp_small"))
    assert np.array_equal(np.asarray(store.panorama(SCAN, "vp_small")), strip[:, FACE:5 * FACE])
    first = np.asarray(store.view(SCAN, "vp_small", 0))
    assert store.cached_viewpoints == [(SCAN, "vp_small")]
    store.view(SCAN, "vp_sami", 0)
    assert store.cached_viewpoints == [(SCAN, "vp_sami")]
    assert np.array_equal(np.asarray(store.view(SCAN, "vp_small", 0)), first)


def test_missing_inputs_name_the_file(scans, monkeypatch) -> None:
    root, conn = scans
    store = _store(scans)
    with pytest.raises(FileNotFoundError, match="vp_none_skybox_small.jpg"):
        store.view(SCAN, "vp_none", 0)
    with pytest.raises(FileNotFoundError, match="not in .*scanA_connectivity.json"):
        store.view(SCAN, "vp_unknown", 0)
    with pytest.raises(FileNotFoundError, match="otherScan_connectivity.json"):
        store.view("otherScan", "vp_small", 0)
    with pytest.raises(ValueError, match="view_index"):
        store.view(SCAN, "vp_small", 36)
    monkeypatch.delenv("TAGAVLM_DATA_DIR", raising=False)
    with pytest.raises(ValueError, match="image_store.connectivity"):
        open_image_store(ImageStoreConfig(kind="skybox_render", path=root))
    monkeypatch.setenv("TAGAVLM_DATA_DIR", str(conn.parent))
    assert open_image_store(ImageStoreConfig(kind="skybox_render", path=root)).poses.folder == conn
    with pytest.raises(ValueError, match="skybox_render' needs camera poses"):  # the plugin reads no harness file
        image_stores.open_image_store(ImageStoreConfig(kind="skybox_render", path=root, connectivity=conn))
    plugin_store = image_stores.open_image_store(
        ImageStoreConfig(kind="skybox_render", path=root, render_width=WIDTH, render_height=HEIGHT),
        poses=ConnectivityPoses(conn))
    assert np.array_equal(np.asarray(plugin_store.view(SCAN, "vp_small", 4)),
                          np.asarray(store.view(SCAN, "vp_small", 4)))
    with pytest.raises(ValueError, match="connectivity is only used"):
        ImageStoreConfig(kind="views", path=root, connectivity=conn)


def test_store_pickles_without_its_cache(scans) -> None:
    import pickle

    store = _store(scans)
    first = np.asarray(store.view(SCAN, "vp_small", 3))
    copy = pickle.loads(pickle.dumps(store))
    assert copy.cached_viewpoints == [] and np.array_equal(np.asarray(copy.view(SCAN, "vp_small", 3)), first)
