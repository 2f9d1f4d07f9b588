"""Fuzzed image stores: a corrupt JPEG / PNG / HDF5 file is an ``ImageStoreError`` naming it.

At the store level (every store kind that decodes files) and through the CLI (``tagavlm decisions``
on a small synthetic world whose pictures are all corrupted the same way): exit 2, the file named,
no traceback, nothing changed.
"""
from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from harness_adapters.synthetic import RenderConfig, WorldConfig, generate_world
from tagavlm_plugin.constants import NUM_VIEWS
from tagavlm_plugin.image_stores import ImageStoreConfig, ImageStoreError, open_image_store
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config, tiny_tokenizer
from tests.reliability.fuzzing import expect_refusal
from tests.reliability.hypothesis_profile import fuzz_settings

SCAN, VP = "scanA", "vp0"
SIGNATURE_BYTES = 3
"""The bytes both PIL plugins identify a file by: ``FF D8 FF`` (JPEG), ``89 'P' 'N'`` (PNG)."""
SKYBOX_STRIP = (6 * 12, 12)
"""(width, height) of a valid six-face skybox strip, so a decodable file is never refused for its shape."""
KEPT_FRACTION = 0.8
"""Truncations keep at most this much of a file: the image data itself is then always cut."""
SMALL_WORLD = WorldConfig(seed=3, seen_houses=1, unseen_houses=1, train_paths_per_house=1, val_paths_per_house=1,
                          rooms_per_house=(2, 2), grid=(2, 1),
                          render=RenderConfig(view_width=16, view_height=12, skybox_face=12))
"""About 600 tiny pictures: generated in a few seconds, corrupted in a fraction of one."""


def _image_bytes(fmt: str, size: tuple[int, int] = (32, 24)) -> bytes:
    buffer = io.BytesIO()
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(buffer, format=fmt)
    return buffer.getvalue()


def truncated(data: bytes, fraction: float) -> bytes:
    return data[: int(fraction * KEPT_FRACTION * len(data))]


def bad_magic(data: bytes, position: int, byte: int) -> bytes:
    out = bytearray(data)
    out[position] = byte if out[position] != byte else (byte + 1) % 256
    return bytes(out)


CORRUPTION = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0, exclude_max=True)),
    st.tuples(st.just("magic"), st.integers(0, SIGNATURE_BYTES - 1), st.integers(0, 255)),
    st.tuples(st.just("garbage"), st.binary(max_size=64).filter(lambda b: not b.startswith((b"\x89PNG", b"\xff\xd8")))),
)
"""How a picture is damaged: cut short, a signature byte changed, or replaced by other bytes."""


def corrupt(data: bytes, how: tuple) -> bytes:
    kind, *args = how
    if kind == "truncate":
        return truncated(data, *args)
    if kind == "magic":
        return bad_magic(data, *args)
    return args[0]


@fuzz_settings(max_examples=20)
@given(fmt=st.sampled_from(["jpg", "png"]), how=CORRUPTION, view=st.integers(0, NUM_VIEWS - 1))
def test_corrupt_view_file_names_the_file(fmt, how, view):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / SCAN / VP
        folder.mkdir(parents=True)
        path = folder / f"{view}.{fmt}"
        path.write_bytes(corrupt(_image_bytes("JPEG" if fmt == "jpg" else "PNG"), how))
        store = open_image_store(ImageStoreConfig(kind="views", path=Path(tmp), ext=fmt))
        with pytest.raises(ImageStoreError, match=f"{path}: not a readable image"):
            store.view(SCAN, VP, view)


@fuzz_settings()
@given(how=CORRUPTION)
def test_corrupt_skybox_strip_names_the_file(how):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / SCAN / "matterport_skybox_images"
        folder.mkdir(parents=True)
        path = folder / f"{VP}_skybox_small.jpg"
        path.write_bytes(corrupt(_image_bytes("JPEG", SKYBOX_STRIP), how))
        store = open_image_store(ImageStoreConfig(kind="skybox", path=Path(tmp)))
        with pytest.raises(ImageStoreError, match=f"{path}: not a readable image"):
            store.panorama(SCAN, VP)


@fuzz_settings()
@given(content=st.binary(max_size=256))
def test_hdf5_file_that_is_not_hdf5_names_the_file(content):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "views.h5"
        path.write_bytes(content)
        store = open_image_store(ImageStoreConfig(kind="hdf5", path=path))
        with pytest.raises(ImageStoreError, match=f"{path}: not a readable HDF5 file"):
            store.view(SCAN, VP, 0)


@pytest.mark.parametrize("write, match", [
    (lambda f, key: f.create_dataset(key, data=np.zeros((NUM_VIEWS, 4, 4, 3), np.float32)), "holds float32, not uint8"),
    (lambda f, key: f.create_dataset(key, data=np.zeros((NUM_VIEWS, 4, 4, 3), np.int64)), "holds int64, not uint8"),
    (lambda f, key: f.create_group(key), "is a group"),
    (lambda f, key: f.create_dataset(key, data=np.zeros((NUM_VIEWS, 4, 4), np.uint8)), "has shape"),
])
def test_hdf5_entry_of_the_wrong_kind_names_key_and_file(tmp_path, write, match):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "views.h5"
    with h5py.File(path, "w") as f:
        write(f, f"{SCAN}_{VP}")
    store = open_image_store(ImageStoreConfig(kind="hdf5", path=path))
    with pytest.raises(ImageStoreError, match=f"'{SCAN}_{VP}' in {path} .*{match}"):
        store.view(SCAN, VP, 0)


@pytest.fixture(scope="module")
def world_and_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz_world")
    world = generate_world(root / "world", SMALL_WORLD)
    checkpoint = root / "ckpt"
    TagaVLMForConditionalGeneration(tiny_config()).save_pretrained(checkpoint)
    tiny_tokenizer().save_pretrained(checkpoint)
    images = Path(world.image_store_config().path)
    originals = {path: path.read_bytes() for path in sorted(images.rglob("*")) if path.is_file()}
    return world, checkpoint, images, originals


@fuzz_settings(max_examples=3)
@given(how=CORRUPTION)
def test_decisions_on_corrupt_pictures_is_a_clean_refusal(world_and_checkpoint, how):
    world, checkpoint, images, originals = world_and_checkpoint
    try:
        for path, data in originals.items():
            path.write_bytes(corrupt(data, how))
        expect_refusal(["decisions", "--checkpoint", checkpoint, "--data-dir", world.root, "--split", "train",
                        "--samples", "2", "--max-instructions", "1"],
                       names=[str(images), "not a readable image"], protect=[world.root, checkpoint])
    finally:
        for path, data in originals.items():
            path.write_bytes(data)
