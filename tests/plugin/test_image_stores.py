"""Image stores on tiny fixture files written in tmp_path (HDF5, MapGPT folders, skybox strips)."""
from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tagavlm_plugin.config_utils import ConfigError, from_dict
from tagavlm_plugin.constants import HORIZON_ROW, NUM_VIEWS, VIEWS_PER_ROW
from tagavlm_plugin.image_stores import (
    SKYBOX_CROPPED_SUFFIX,
    SKYBOX_FACES,
    SKYBOX_SUBDIR,
    SKYBOX_SUFFIX,
    CachedImageStore,
    HDF5ViewStore,
    ImageStoreConfig,
    SkyboxPanoramaStore,
    StitchedPanoramaStore,
    ViewFolderStore,
    compose_side_by_side,
    node_image,
    open_image_store,
)

SCAN = "scanA"
VP = "vp0"
VIEW_H, VIEW_W = 6, 8


def view_colour(view_index: int) -> tuple[int, int, int]:
    """A distinct RGB colour per view so tests can tell views (and channel orders) apart."""
    return (10 + view_index * 6, 200 - view_index * 5, 3 + view_index)


def write_view_folder(root: Path, ext: str = "png") -> Path:
    folder = root / SCAN / VP
    folder.mkdir(parents=True)
    for ix in range(NUM_VIEWS):
        Image.new("RGB", (VIEW_W, VIEW_H), view_colour(ix)).save(folder / f"{ix}.{ext}")
    return root


def write_hdf5(path: Path) -> Path:
    h5py = pytest.importorskip("h5py")
    rgb = np.stack([np.full((VIEW_H, VIEW_W, 3), view_colour(ix), np.uint8) for ix in range(NUM_VIEWS)])
    with h5py.File(path, "w") as f:
        f.create_dataset(f"{SCAN}_{VP}", data=rgb[..., ::-1])  # stored BGR like the authors' file
    return path


@dataclass(frozen=True)
class FakeNodeImage:
    kind: str
    viewpoint: str
    views: tuple = ()


def test_view_folder_reads_each_view_and_names_missing_file(tmp_path):
    store = ViewFolderStore(write_view_folder(tmp_path), ext="png")
    for ix in (0, 13, 35):
        img = store.view(SCAN, VP, ix)
        assert img.mode == "RGB" and img.size == (VIEW_W, VIEW_H)
        assert img.getpixel((0, 0)) == view_colour(ix)
    with pytest.raises(FileNotFoundError, match=r"nope[/\\]7\.png"):
        store.view(SCAN, "nope", 7)
    with pytest.raises(ValueError, match="view_index"):
        store.view(SCAN, VP, NUM_VIEWS)
    with pytest.raises(FileNotFoundError, match="view folder"):
        ViewFolderStore(tmp_path / "missing")


def test_hdf5_converts_bgr_to_rgb_and_can_keep_stored_order(tmp_path):
    path = write_hdf5(tmp_path / "views.hdf5")
    rgb_store = HDF5ViewStore(path)
    bgr_store = HDF5ViewStore(path, channel_order="bgr-as-stored")
    colour = view_colour(5)
    assert rgb_store.view(SCAN, VP, 5).getpixel((2, 2)) == colour
    assert bgr_store.view(SCAN, VP, 5).getpixel((2, 2)) == colour[::-1]
    with pytest.raises(FileNotFoundError, match=r"'scanA_other'.*views\.hdf5"):
        rgb_store.view(SCAN, "other", 0)
    # pickling (DataLoader workers) drops the handle and reopens on use
    clone = pickle.loads(pickle.dumps(rgb_store))
    assert clone.view(SCAN, VP, 1).getpixel((0, 0)) == view_colour(1)
    rgb_store.close()
    assert rgb_store.view(SCAN, VP, 2).getpixel((0, 0)) == view_colour(2)  # reopens after close
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        HDF5ViewStore(tmp_path / "missing.h5")
    with pytest.raises(ValueError, match="channel_order"):
        HDF5ViewStore(path, channel_order="bgr")


def test_hdf5_rejects_wrong_shape(tmp_path):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset(f"{SCAN}_{VP}", data=np.zeros((12, 4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"shape \(12, 4, 4, 3\)"):
        HDF5ViewStore(path).view(SCAN, VP, 0)


def test_stitched_panorama_is_horizon_row_in_heading_order(tmp_path):
    store = StitchedPanoramaStore(ViewFolderStore(write_view_folder(tmp_path), ext="png"))
    pano = store.panorama(SCAN, VP)
    assert pano.size == (VIEW_W * VIEWS_PER_ROW, VIEW_H)
    for col in range(VIEWS_PER_ROW):
        centre = (col * VIEW_W + VIEW_W // 2, VIEW_H // 2)
        assert pano.getpixel(centre) == view_colour(HORIZON_ROW * VIEWS_PER_ROW + col)
    # view-only stores stitch on their own too
    assert np.array_equal(np.asarray(ViewFolderStore(tmp_path, ext="png").panorama(SCAN, VP)), np.asarray(pano))


FACE = 16
FACE_COLOURS = [(250, 250, 250), (200, 20, 20), (20, 200, 20), (20, 20, 200), (200, 200, 20), (10, 10, 10)]


def write_skybox(root: Path, viewpoint: str = VP, width: int = SKYBOX_FACES * FACE) -> Path:
    """A six-face strip: up, four sides, down, each face one flat colour."""
    folder = root / SCAN / SKYBOX_SUBDIR
    folder.mkdir(parents=True, exist_ok=True)
    strip = Image.new("RGB", (width, FACE))
    for k, colour in enumerate(FACE_COLOURS):
        strip.paste(colour, (k * FACE, 0, (k + 1) * FACE, FACE))
    strip.save(folder / f"{viewpoint}{SKYBOX_SUFFIX}", quality=100)
    return root


def test_skybox_reads_panorama_and_delegates_views(tmp_path):
    sky = write_skybox(tmp_path / "sky")
    alone = SkyboxPanoramaStore(sky)
    pano = np.asarray(alone.panorama(SCAN, VP), int)
    assert pano.shape == (FACE, 4 * FACE, 3)  # the four side faces
    for k in range(4):
        assert np.abs(pano[FACE // 2, k * FACE + FACE // 2] - FACE_COLOURS[k + 1]).max() <= 8  # jpeg tolerance
    full = SkyboxPanoramaStore(sky, faces="all").panorama(SCAN, VP)
    assert full.size == (SKYBOX_FACES * FACE, FACE)
    write_skybox(sky, "odd", width=SKYBOX_FACES * FACE + 3)
    with pytest.raises(ValueError, match="6 cube faces"):
        alone.panorama(SCAN, "odd")
    with pytest.raises(FileNotFoundError, match=f"other{SKYBOX_SUFFIX}"):
        alone.panorama(SCAN, "other")
    with pytest.raises(LookupError, match="no discrete views"):
        alone.view(SCAN, VP, 0)
    with_views = SkyboxPanoramaStore(sky, views=ViewFolderStore(write_view_folder(tmp_path / "v"), ext="png"))
    assert with_views.view(SCAN, VP, 3).getpixel((0, 0)) == view_colour(3)


@pytest.mark.parametrize("faces", ["sides", "all"])
def test_skybox_uses_the_authors_cropped_file_as_is_and_names_the_source_once(tmp_path, capsys, faces):
    """Issue 29 §4: ``{vp}_skybox_small_cropped.jpg`` wins over the strip and is not cropped again
    (whatever ``faces``); each source used prints one stderr line, once per store."""
    sky = write_skybox(tmp_path / "sky")
    write_skybox(sky, "plain")
    theirs = Image.new("RGB", (3 * FACE, FACE), (90, 140, 30))  # not 6 faces: a crop would fail
    theirs.save(sky / SCAN / SKYBOX_SUBDIR / f"{VP}{SKYBOX_CROPPED_SUFFIX}", quality=100)
    store = SkyboxPanoramaStore(sky, faces=faces)
    assert store.panorama_path(SCAN, VP).name == f"{VP}{SKYBOX_CROPPED_SUFFIX}"
    assert store.panorama_path(SCAN, "plain").name == f"plain{SKYBOX_SUFFIX}"
    for _ in range(2):
        pano = np.asarray(store.panorama(SCAN, VP), int)
        assert pano.shape == (FACE, 3 * FACE, 3) and np.abs(pano[FACE // 2, FACE] - (90, 140, 30)).max() <= 8
    assert store.panorama(SCAN, "plain").size == ((4 if faces == "sides" else SKYBOX_FACES) * FACE, FACE)
    store.panorama(SCAN, "plain")
    assert pickle.loads(pickle.dumps(store)).panorama(SCAN, VP).size == (3 * FACE, FACE)  # DataLoader workers
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and all(line.startswith(f"tagavlm: panoramas from {sky}: ") for line in lines)
    assert f"{SKYBOX_CROPPED_SUFFIX} files, used as-is" in lines[0]
    assert f"skybox_faces: {faces}" in lines[1] and SKYBOX_SUFFIX in lines[1]


def test_compose_side_by_side_resizes_to_common_height():
    a = Image.new("RGB", (4, 10), (255, 0, 0))
    b = Image.new("RGB", (6, 5), (0, 0, 255))
    out = compose_side_by_side([a, b])
    assert out.size == (4 + 12, 10)
    assert out.getpixel((1, 5)) == (255, 0, 0) and out.getpixel((10, 5)) == (0, 0, 255)
    assert compose_side_by_side([a, b], height=5).size == (2 + 6, 5)
    with pytest.raises(ValueError, match="at least one"):
        compose_side_by_side([])


def test_node_image_panorama_and_views(tmp_path):
    store = ViewFolderStore(write_view_folder(tmp_path), ext="png")
    pano = node_image(store, SCAN, FakeNodeImage("panorama", VP))
    assert pano.size == (VIEW_W * VIEWS_PER_ROW, VIEW_H)
    cand = node_image(store, SCAN, FakeNodeImage("views", "cand", ((VP, 4), (VP, 20))))
    assert cand.size == (2 * VIEW_W, VIEW_H)
    assert cand.getpixel((0, 0)) == view_colour(4) and cand.getpixel((VIEW_W, 0)) == view_colour(20)
    with pytest.raises(ValueError, match="no views"):
        node_image(store, SCAN, FakeNodeImage("views", "cand"))
    with pytest.raises(ValueError, match="'map'"):
        node_image(store, SCAN, FakeNodeImage("map", VP))


def test_cached_store_hits_and_returns_copies(tmp_path):
    store = CachedImageStore(ViewFolderStore(write_view_folder(tmp_path), ext="png"), max_items=2)
    first = store.view(SCAN, VP, 0)
    first.paste((0, 0, 0), (0, 0, VIEW_W, VIEW_H))  # caller scribbles on its copy
    assert store.view(SCAN, VP, 0).getpixel((0, 0)) == view_colour(0)
    assert (store.hits, store.misses) == (1, 1)
    store.view(SCAN, VP, 1)
    store.view(SCAN, VP, 2)  # evicts view 0 (LRU, 2 items)
    store.view(SCAN, VP, 0)
    assert store.misses == 4


def test_config_validation_and_open(tmp_path):
    views_root = write_view_folder(tmp_path / "views")
    h5 = write_hdf5(tmp_path / "v.h5")
    assert isinstance(open_image_store(ImageStoreConfig(kind="views", path=views_root, ext="png")), ViewFolderStore)
    hdf5 = open_image_store(ImageStoreConfig(kind="hdf5", path=h5, channel_order="bgr-as-stored"))
    assert hdf5.view(SCAN, VP, 0).getpixel((0, 0)) == view_colour(0)[::-1]
    stitched = open_image_store(ImageStoreConfig(kind="stitched", path=h5))
    assert isinstance(stitched, StitchedPanoramaStore) and isinstance(stitched.views, HDF5ViewStore)
    cached = open_image_store(ImageStoreConfig(kind="views", path=views_root, ext="png", cache_size=8))
    assert isinstance(cached, CachedImageStore)
    sky = open_image_store(ImageStoreConfig(kind="skybox", path=tmp_path, views_path=h5, skybox_faces="all"))
    assert isinstance(sky, SkyboxPanoramaStore) and isinstance(sky.views, HDF5ViewStore) and sky.faces == "all"
    with pytest.raises(ValueError, match="skybox_faces"):
        ImageStoreConfig(kind="skybox", path=tmp_path, skybox_faces="ring")
    with pytest.raises(ValueError, match="HDF5 file"):
        ImageStoreConfig(kind="hdf5", path=views_root)
    with pytest.raises(ValueError, match="views_path"):
        ImageStoreConfig(kind="views", path=views_root, views_path=h5)
    with pytest.raises(ValueError, match="path is not set"):
        open_image_store(ImageStoreConfig(kind="views"))
    with pytest.raises(ConfigError, match="image_store.*channel_order"):
        from_dict(ImageStoreConfig, {"kind": "hdf5", "path": str(h5), "channel_order": "bgr"}, "image_store")
    with pytest.raises(ConfigError, match="kind"):
        from_dict(ImageStoreConfig, {"kind": "lmdb", "path": "x"}, "image_store")
