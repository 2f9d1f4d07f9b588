"""Camera poses for ``image_store.kind: skybox_render``, read from Matterport connectivity files.

The plugin's :class:`~tagavlm_plugin.image_stores.SkyboxRenderStore` renders with whatever
``poses(scan, viewpoint)`` callable it is given and never reads a harness file; this module is
that callable for R2R data (``{folder}/{scan}_connectivity.json``: ``image_id`` and the row-major
4x4 ``pose`` of every viewpoint) and the :func:`open_image_store` every harness-side caller uses.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

from tagavlm_plugin import image_stores
from tagavlm_plugin.errors import read_json_file

DATA_DIR_ENV = "TAGAVLM_DATA_DIR"
"""The data folder (``r2r/``, ``connectivity/``) that an unset ``image_store.connectivity`` falls back to."""


class ConnectivityPoses:
    """``poses(scan, viewpoint)`` from ``{folder}/{scan}_connectivity.json``, each file read once."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"connectivity folder not found: {self.folder}")
        self._poses: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()

    def _scan(self, scan: str) -> dict[str, Any]:
        with self._lock:
            poses = self._poses.get(scan)
            if poses is None:
                path = self.folder / f"{scan}_connectivity.json"
                if not path.is_file():
                    raise FileNotFoundError(f"connectivity file for scan {scan!r} not found: {path}")
                items = read_json_file(path, "connectivity file", ValueError)
                try:
                    poses = {item["image_id"]: item["pose"] for item in items}
                except (TypeError, KeyError) as exc:
                    raise ValueError(f"{path}: not a connectivity file with image_id/pose per viewpoint "
                                     f"({exc})") from exc
                self._poses[scan] = poses
        return poses

    def __call__(self, scan: str, viewpoint: str) -> Any:
        poses = self._scan(scan)
        if viewpoint not in poses:
            raise FileNotFoundError(f"viewpoint {viewpoint!r} not in {self.folder / f'{scan}_connectivity.json'}")
        return poses[viewpoint]

    def __getstate__(self) -> dict:
        """Pickled (into DataLoader workers) without its lock."""
        state = self.__dict__.copy()
        state["_lock"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()


def connectivity_folder(cfg: image_stores.ImageStoreConfig) -> Path:
    """``cfg.connectivity``, else ``$TAGAVLM_DATA_DIR/connectivity``; ValueError naming the field when neither."""
    if cfg.connectivity is not None:
        return Path(cfg.connectivity)
    data_dir = os.environ.get(DATA_DIR_ENV)
    if data_dir is None:
        raise ValueError(f"image_store.connectivity: not set (kind 'skybox_render' needs the camera poses); "
                         f"set it to the connectivity folder or set {DATA_DIR_ENV}")
    return Path(data_dir) / "connectivity"


def open_image_store(cfg: image_stores.ImageStoreConfig) -> image_stores.ImageStore:
    """:func:`tagavlm_plugin.image_stores.open_image_store` with the camera poses ``skybox_render`` needs."""
    poses = ConnectivityPoses(connectivity_folder(cfg)) if cfg.kind == "skybox_render" else None
    return image_stores.open_image_store(cfg, poses=poses)
