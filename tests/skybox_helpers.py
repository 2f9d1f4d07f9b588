"""Helpers of the tests that run on Matterport-layout skybox folders (the ``skybox_render`` store)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from tagavlm_plugin.image_stores import SkyboxRenderStore
from tagavlm_plugin.skybox_renderer import NUM_FACES, SMALL_SUFFIX, faces_to_strip, small_strip_path, write_strip_jpeg


def write_random_strips(root: Path, nodes: Iterable[tuple[str, str]], face: int, seed: int = 0) -> None:
    """``root/{scan}/matterport_skybox_images/{vp}_skybox_small.jpg`` of random ``face``-px faces, for each node."""
    rng = np.random.default_rng(seed)
    for scan, vp in nodes:
        target = small_strip_path(root, scan, vp)
        target.parent.mkdir(parents=True, exist_ok=True)
        faces = [rng.integers(0, 256, (face, face, 3), dtype=np.uint8) for _ in range(NUM_FACES)]
        write_strip_jpeg(faces_to_strip(faces), target)


def files_other_than_strips(root: Path) -> list[Path]:
    """Every file under ``root`` that is not a ``_skybox_small.jpg`` strip (empty: strips are the only images)."""
    return [p for p in root.rglob("*") if p.is_file() and not p.name.endswith(SMALL_SUFFIX)]


def count_rendering_calls(monkeypatch) -> dict[str, int]:
    """Counts, live, the store's rendered views (``view``) and panoramas (``panorama``) from now on."""
    calls = {"view": 0, "panorama": 0}
    view_array, panorama = SkyboxRenderStore.view_array, SkyboxRenderStore.panorama

    def counted_view(self, *args):
        calls["view"] += 1
        return view_array(self, *args)

    def counted_panorama(self, *args):
        calls["panorama"] += 1
        return panorama(self, *args)

    monkeypatch.setattr(SkyboxRenderStore, "view_array", counted_view)
    monkeypatch.setattr(SkyboxRenderStore, "panorama", counted_panorama)
    return calls
