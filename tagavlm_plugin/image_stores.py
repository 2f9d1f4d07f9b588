"""Image stores: one interface over the places VLN code keeps its pictures.

The agent needs two kinds of image per node (DESIGN.md §2, "Node images"): a *panorama* of a
visited or current viewpoint, and the *discrete view* (one of 36) in which a candidate was seen from
an adjacent visited node. Harnesses keep them in different layouts:

* the TagaVLM authors' HDF5 file, one ``uint8`` array ``(36, H, W, 3)`` per key ``"{scan}_{vp}"``,
  stored in OpenCV BGR order (:class:`HDF5ViewStore`);
* MapGPT's folder of discrete views ``{root}/{scan}/{vp}/{view_index}.jpg`` (:class:`ViewFolderStore`);
* the Matterport skybox strips ``{root}/{scan}/matterport_skybox_images/{vp}_skybox_small.jpg``
  (:class:`SkyboxPanoramaStore`);
* nothing at all for panoramas, in which case one is stitched from the 12 horizon views
  (:class:`StitchedPanoramaStore`);
* only the Matterport download (skybox strips or the six raw ``_sami`` faces) plus the connectivity
  poses: discrete views rendered on demand as MatterSim would (:class:`SkyboxRenderStore`).

Every store returns RGB ``PIL.Image.Image`` objects; a missing image raises ``FileNotFoundError``
naming the file (and, for HDF5, the key), because a silently black picture would train or evaluate
a model on nothing. A file that is there but cannot be decoded (a corrupt or truncated JPEG/PNG, an
HDF5 file that is not one, a view array of the wrong dtype) raises :class:`ImageStoreError`, naming it.

    store = open_image_store(ImageStoreConfig(kind="views", path="/data/mapgpt_views"))
    pano = store.panorama("17DRP5sb8fy", "10c252c90fa24ef3b698c6f54d984c5c")
"""
from __future__ import annotations

import abc
import math
import os
import sys
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np
from PIL import Image

from .constants import HORIZON_ROW, NUM_VIEWS, VIEWS_PER_ROW
from .image_files import IMAGE_DECODE_ERRORS, ImageStoreError, open_rgb  # noqa: F401  (re-exported)

ChannelOrder = Literal["rgb", "bgr-as-stored"]
"""``rgb``: convert the HDF5's BGR arrays to RGB (correct colours). ``bgr-as-stored``: hand the
arrays over unchanged, because the authors' checkpoint was trained on BGR pixels read as RGB."""

HDF5_SUFFIXES = (".h5", ".hdf5")
"""File suffixes that :func:`open_image_store` treats as an HDF5 view file."""

SKYBOX_SUBDIR = "matterport_skybox_images"
"""Matterport's per-scan folder of skybox images."""

SKYBOX_SUFFIX = "_skybox_small.jpg"
"""File name suffix of the small skybox strip (``{vp}_skybox_small.jpg``)."""

SKYBOX_CROPPED_SUFFIX = "_skybox_small_cropped.jpg"
"""The authors' panorama file (``{vp}_skybox_small_cropped.jpg``): their agent reads it, their crop is
not released; :class:`SkyboxPanoramaStore` uses such a file as-is when it is there."""

SKYBOX_FACES = 6
"""MatterSim's ``downsize_skybox.py`` puts the six cube faces side by side: up, the four sides
(heading increasing left to right), down."""

SKYBOX_SIDE_FACES = slice(1, 5)
"""Faces 1..4: the 360° ring around the horizon, the part of the strip a panorama node shows."""

IMAGE_STORE_KINDS = ("hdf5", "views", "skybox", "stitched", "skybox_render")
"""The ``kind`` values of :class:`ImageStoreConfig`."""

PoseSource = Callable[[str, str], Sequence[float]]
"""``poses(scan, viewpoint)`` -> the viewpoint's row-major 4x4 camera pose (16 numbers)."""

SkyboxFaces = Literal["sides", "all"]
"""``sides``: the four side faces (a 360° strip without the floor/ceiling faces); ``all``: the file."""


def _check_view_index(view_index: int) -> int:
    if isinstance(view_index, bool) or not isinstance(view_index, (int, np.integer)):
        raise TypeError(f"view_index must be an integer in [0, {NUM_VIEWS}), got {view_index!r}")
    if not 0 <= int(view_index) < NUM_VIEWS:
        raise ValueError(f"view_index must be in [0, {NUM_VIEWS}), got {view_index}")
    return int(view_index)


class ImageStore(abc.ABC):
    """Panoramas and discrete views of the viewpoints of a set of scans, as RGB PIL images."""

    @abc.abstractmethod
    def panorama(self, scan: str, viewpoint: str) -> Image.Image:
        """The panorama of ``viewpoint`` (what a visited or current node shows)."""

    @abc.abstractmethod
    def view(self, scan: str, viewpoint: str, view_index: int) -> Image.Image:
        """Discrete view ``view_index`` (``12·row + col``, see DESIGN.md §3) from ``viewpoint``."""

    def close(self) -> None:
        """Release open files (no-op for folder stores)."""

    def __enter__(self) -> "ImageStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def stitch_horizon_panorama(views: ImageStore, scan: str, viewpoint: str) -> Image.Image:
    """A panorama made of the 12 horizon views (row ``HORIZON_ROW``), headings 0°..330° left to right.

    Used when a dataset ships discrete views but no panorama file: heading increases clockwise,
    so concatenating the views in heading order gives a left-to-right 360° strip like a skybox.
    """
    first = HORIZON_ROW * VIEWS_PER_ROW
    images = [views.view(scan, viewpoint, first + col) for col in range(VIEWS_PER_ROW)]
    return compose_side_by_side(images)


class _ViewOnlyStore(ImageStore):
    """A store that holds discrete views only; its panoramas are stitched from the horizon row."""

    def panorama(self, scan: str, viewpoint: str) -> Image.Image:
        return stitch_horizon_panorama(self, scan, viewpoint)


HDF5_CHANNEL_ORDER_ATTR = "channel_order"
"""File attribute naming the stored channel order (``rgb`` or ``bgr``), written by ``tagavlm render-views``;
a file without it (the authors') holds BGR, as MatterSim's ``state.rgb`` is."""


class HDF5ViewStore(_ViewOnlyStore):
    """The authors' HDF5 of 36 MatterSim views per ``"{scan}_{vp}"`` (``uint8 (36, H, W, 3)``, BGR).

    The stored order is the file's ``channel_order`` attribute when present (``render-views`` writes
    RGB by default), else BGR. ``channel_order="rgb"`` returns true colours either way;
    ``"bgr-as-stored"`` returns BGR (what the authors' checkpoint saw), swapping an RGB file.

    The file is opened on first use (``h5py`` is imported lazily, it is an optional dependency),
    and reopened after a ``fork``/pickling, since an h5py handle must not cross processes.
    """

    def __init__(self, path: str | os.PathLike, channel_order: ChannelOrder = "rgb") -> None:
        if channel_order not in ("rgb", "bgr-as-stored"):
            raise ValueError(f"channel_order must be 'rgb' or 'bgr-as-stored', got {channel_order!r}")
        self.path = Path(path)
        self.channel_order: ChannelOrder = channel_order
        self._file: Any = None
        self._pid: int | None = None
        self._stored_rgb = False
        self._lock = threading.Lock()
        if not self.path.is_file():
            raise FileNotFoundError(f"HDF5 view file not found: {self.path}")

    def _handle(self) -> Any:
        if self._file is None or self._pid != os.getpid():
            try:
                import h5py
            except ImportError as exc:  # pragma: no cover - depends on the environment
                raise ImportError("HDF5ViewStore needs h5py: pip install 'tagavlm-plugin[hdf5]'") from exc
            try:
                self._file = h5py.File(self.path, "r")
            except OSError as error:
                raise ImageStoreError(f"{self.path}: not a readable HDF5 file: {error}") from None
            self._pid = os.getpid()
            stored = self._file.attrs.get(HDF5_CHANNEL_ORDER_ATTR, "bgr")
            stored = stored.decode() if isinstance(stored, bytes) else str(stored)
            if stored not in ("rgb", "bgr"):
                raise ImageStoreError(f"{self.path}: attribute {HDF5_CHANNEL_ORDER_ATTR!r} is {stored!r}, "
                                      "expected 'rgb' or 'bgr'")
            self._stored_rgb = stored == "rgb"
        return self._file

    def view_array(self, scan: str, viewpoint: str, view_index: int) -> np.ndarray:
        """The raw ``(H, W, 3)`` uint8 array of one view in the configured channel order."""
        index = _check_view_index(view_index)
        key = f"{scan}_{viewpoint}"
        with self._lock:
            handle = self._handle()
            if key not in handle:
                raise FileNotFoundError(f"HDF5 key {key!r} not found in {self.path}")
            dataset = handle[key]
            if not hasattr(dataset, "ndim"):
                raise ImageStoreError(f"HDF5 key {key!r} in {self.path} is a group, not a ({NUM_VIEWS}, H, W, 3) array")
            if dataset.ndim != 4 or dataset.shape[0] != NUM_VIEWS or dataset.shape[-1] != 3:
                raise ImageStoreError(
                    f"HDF5 key {key!r} in {self.path} has shape {dataset.shape}; expected ({NUM_VIEWS}, H, W, 3)"
                )
            if dataset.dtype != np.uint8:  # a cast would silently wrap or truncate other dtypes
                raise ImageStoreError(f"HDF5 key {key!r} in {self.path} holds {dataset.dtype}, not uint8 pixels")
            try:
                array = np.asarray(dataset[index])  # (H, W, 3)
            except OSError as error:
                raise ImageStoreError(f"HDF5 key {key!r} in {self.path} cannot be read: {error}") from None
        if (self.channel_order == "rgb") != self._stored_rgb:
            array = array[..., ::-1]  # swap R and B: the file's order is not the one asked for
        return np.ascontiguousarray(array)

    def view(self, scan: str, viewpoint: str, view_index: int) -> Image.Image:
        return Image.fromarray(self.view_array(scan, viewpoint, view_index), mode="RGB")

    def close(self) -> None:
        with self._lock:
            if self._file is not None and self._pid == os.getpid():
                self._file.close()
            self._file = None
            self._pid = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"], state["_pid"], state["_lock"] = None, None, None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()


class ViewFolderStore(_ViewOnlyStore):
    """MapGPT's discrete views: ``{root}/{scan}/{vp}/{view_index}.{ext}``."""

    def __init__(self, root: str | os.PathLike, ext: str = "jpg") -> None:
        self.root = Path(root)
        self.ext = ext.lstrip(".")
        if not self.ext:
            raise ValueError("ext must name a file extension such as 'jpg'")
        if not self.root.is_dir():
            raise FileNotFoundError(f"view folder not found: {self.root}")

    def view_path(self, scan: str, viewpoint: str, view_index: int) -> Path:
        return self.root / scan / viewpoint / f"{_check_view_index(view_index)}.{self.ext}"

    def view(self, scan: str, viewpoint: str, view_index: int) -> Image.Image:
        return open_rgb(self.view_path(scan, viewpoint, view_index))


class SkyboxPanoramaStore(ImageStore):
    """Skybox strips ``{root}/{scan}/matterport_skybox_images/{vp}_skybox_small.jpg`` as panoramas.

    The file holds the six cube faces side by side (``SKYBOX_FACES``); by default the panorama is
    cropped to the four side faces, the 360° view around the horizon, because the up and down
    faces (ceiling, floor) cost image area and carry little for navigation. That crop is our
    reconstruction of the authors' ``{vp}_skybox_small_cropped.jpg`` files (their crop is not
    released): where such a file is there it is the panorama, used as-is (``faces`` does not apply).
    The first panorama read from each of the two sources prints one line to stderr naming it.
    Discrete views are not part of the skybox layout; they are delegated to ``views``.
    """

    def __init__(self, root: str | os.PathLike, views: ImageStore | None = None,
                 faces: SkyboxFaces = "sides") -> None:
        if faces not in ("sides", "all"):
            raise ValueError(f"faces must be 'sides' or 'all', got {faces!r}")
        self.root = Path(root)
        self.views = views
        self.faces: SkyboxFaces = faces
        self._announced: set[bool] = set()  # no lock: the store is pickled for DataLoader workers
        if not self.root.is_dir():
            raise FileNotFoundError(f"skybox folder not found: {self.root}")

    def panorama_path(self, scan: str, viewpoint: str) -> Path:
        """The authors' ``_cropped`` file when it is there, else the skybox strip."""
        folder = self.root / scan / SKYBOX_SUBDIR
        cropped = folder / f"{viewpoint}{SKYBOX_CROPPED_SUFFIX}"
        return cropped if cropped.is_file() else folder / f"{viewpoint}{SKYBOX_SUFFIX}"

    def _announce(self, cropped: bool) -> None:
        """One stderr line the first time each panorama source is used (once per run and source; a
        DataLoader worker, which gets a copy, prints its own)."""
        if cropped in self._announced:
            return
        self._announced.add(cropped)
        if cropped:
            source = f"the authors' {{vp}}{SKYBOX_CROPPED_SUFFIX} files, used as-is"
        elif self.faces == "sides":
            source = (f"{{vp}}{SKYBOX_SUFFIX} strips cropped to the 4 side faces (skybox_faces: sides, "
                      "our reconstruction of the authors' crop)")
        else:
            source = f"{{vp}}{SKYBOX_SUFFIX} strips, all 6 faces (skybox_faces: all)"
        print(f"tagavlm: panoramas from {self.root}: {source}", file=sys.stderr, flush=True)

    def panorama(self, scan: str, viewpoint: str) -> Image.Image:
        path = self.panorama_path(scan, viewpoint)
        strip = open_rgb(path)
        cropped = path.name.endswith(SKYBOX_CROPPED_SUFFIX)
        self._announce(cropped)
        if cropped or self.faces == "all":
            return strip
        face = strip.width // SKYBOX_FACES
        if face < 1 or strip.width != SKYBOX_FACES * face:
            raise ValueError(
                f"{path}: width {strip.width} is not {SKYBOX_FACES} cube faces side by side; "
                "use faces='all' (config: skybox_faces) for other panorama layouts"
            )
        sides = SKYBOX_SIDE_FACES
        return strip.crop((sides.start * face, 0, sides.stop * face, strip.height))

    def view(self, scan: str, viewpoint: str, view_index: int) -> Image.Image:
        if self.views is None:
            raise LookupError(
                f"SkyboxPanoramaStore({self.root}) has no discrete views: pass views=HDF5ViewStore(...) "
                "or ViewFolderStore(...) (config: views_path)"
            )
        return self.views.view(scan, viewpoint, view_index)

    def close(self) -> None:
        if self.views is not None:
            self.views.close()


class SkyboxRenderStore(ImageStore):
    """Discrete views rendered on demand from the Matterport skyboxes, as MatterSim renders them.

    ``root`` is a Matterport scans folder (``{root}/{scan}/matterport_skybox_images/``) holding, per
    viewpoint, either the ``{vp}_skybox_small.jpg`` strip or the six raw ``{vp}_skybox{0..5}_sami.jpg``
    faces (detected per viewpoint; the strip wins when both exist; raw faces are area-downsized to
    512 px in memory as ``downsize_skybox.py`` does, without its JPEG round trip). ``poses(scan,
    viewpoint)`` gives each viewpoint's row-major 4x4 camera pose (the harness reads them, e.g.
    ``harness_adapters.camera_poses.ConnectivityPoses`` from Matterport connectivity files; a
    missing one raises an error naming its source). Nothing is pre-rendered:
    the first request for a viewpoint decodes its skybox into a cube texture (kept in an LRU of
    ``cache_viewpoints`` viewpoints, with the views rendered from it so far); each view is one
    sampling call of :class:`~tagavlm_plugin.skybox_renderer.SkyboxRenderer`.

    Panoramas are the skybox strip (the authors' node images), cropped like
    :class:`SkyboxPanoramaStore` (``faces``). ``channel_order`` applies to the discrete views as in
    :class:`HDF5ViewStore`: ``bgr-as-stored`` hands over the BGR pixels MatterSim returns read as RGB,
    which is what the authors' checkpoint was trained on.
    """

    def __init__(self, root: str | os.PathLike, poses: PoseSource, width: int = 640, height: int = 480,
                 vfov_deg: float = 60.0, channel_order: ChannelOrder = "rgb", faces: SkyboxFaces = "sides",
                 cache_viewpoints: int = 8, device: str = "cpu") -> None:
        from .skybox_renderer import Camera, SkyboxRenderer

        if channel_order not in ("rgb", "bgr-as-stored"):
            raise ValueError(f"channel_order must be 'rgb' or 'bgr-as-stored', got {channel_order!r}")
        if faces not in ("sides", "all"):
            raise ValueError(f"faces must be 'sides' or 'all', got {faces!r}")
        if cache_viewpoints < 1:
            raise ValueError(f"cache_viewpoints must be >= 1, got {cache_viewpoints}")
        if not callable(poses):
            raise TypeError(f"poses must be a callable (scan, viewpoint) -> 4x4 pose, got {type(poses).__name__}")
        self.root = Path(root)
        self.poses = poses
        if not self.root.is_dir():
            raise FileNotFoundError(f"skybox folder not found: {self.root}")
        self.channel_order: ChannelOrder = channel_order
        self.faces: SkyboxFaces = faces
        self.cache_viewpoints = cache_viewpoints
        self.renderer = SkyboxRenderer(Camera(width=width, height=height, vfov=math.radians(vfov_deg)), device=device)
        self._entries: OrderedDict[tuple[str, str], _RenderedViewpoint] = OrderedDict()
        self._lock = threading.RLock()

    def pose(self, scan: str, viewpoint: str) -> Sequence[float]:
        """The viewpoint's row-major 4x4 camera pose (from ``poses``)."""
        return self.poses(scan, viewpoint)

    def _entry(self, scan: str, viewpoint: str) -> "_RenderedViewpoint":
        from .skybox_renderer import (
            CubeTexture,
            detect_skybox_kind,
            faces_to_strip,
            load_sami_faces,
            load_skybox_strip,
            small_strip_path,
        )

        key = (scan, viewpoint)
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                return entry
            pose = self.pose(scan, viewpoint)
            if detect_skybox_kind(self.root, scan, viewpoint) == "small":
                strip = load_skybox_strip(small_strip_path(self.root, scan, viewpoint))
            else:
                strip = faces_to_strip(load_sami_faces(self.root, scan, viewpoint))
            entry = _RenderedViewpoint(strip, CubeTexture.from_strip(strip, self.renderer.device), pose)
            self._entries[key] = entry
            while len(self._entries) > self.cache_viewpoints:
                self._entries.popitem(last=False)
            return entry

    def view_array(self, scan: str, viewpoint: str, view_index: int) -> np.ndarray:
        """One rendered view ``(H, W, 3)`` uint8 in the configured channel order."""
        index = _check_view_index(view_index)
        with self._lock:
            entry = self._entry(scan, viewpoint)
            array = entry.views.get(index)
            if array is None:
                array = self.renderer.render_discrete(entry.texture, entry.pose, [index])[0].cpu().numpy()
                entry.views[index] = array
        if self.channel_order == "bgr-as-stored":
            array = array[..., ::-1]
        return np.ascontiguousarray(array)

    def view(self, scan: str, viewpoint: str, view_index: int) -> Image.Image:
        return Image.fromarray(self.view_array(scan, viewpoint, view_index), mode="RGB")

    def panorama(self, scan: str, viewpoint: str) -> Image.Image:
        with self._lock:
            strip = self._entry(scan, viewpoint).strip
        if self.faces == "all":
            return Image.fromarray(strip, mode="RGB")
        face = strip.shape[0]
        sides = strip[:, SKYBOX_SIDE_FACES.start * face:SKYBOX_SIDE_FACES.stop * face]
        return Image.fromarray(np.ascontiguousarray(sides), mode="RGB")

    @property
    def cached_viewpoints(self) -> list[tuple[str, str]]:
        """``(scan, viewpoint)`` keys of the LRU, least recently used first."""
        with self._lock:
            return list(self._entries)

    def close(self) -> None:
        with self._lock:
            self._entries.clear()

    def __getstate__(self) -> dict:
        """Pickled (e.g. into DataLoader workers) without its lock and cached textures."""
        state = self.__dict__.copy()
        state["_lock"], state["_entries"] = None, OrderedDict()
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.RLock()


@dataclass
class _RenderedViewpoint:
    """A viewpoint's decoded strip (RGB), its cube texture, its pose, and the views rendered so far."""

    strip: np.ndarray
    texture: Any
    pose: list[float]
    views: dict[int, np.ndarray] = field(default_factory=dict)


class StitchedPanoramaStore(ImageStore):
    """Wraps any store; panoramas are always stitched from its 12 horizon views."""

    def __init__(self, views: ImageStore) -> None:
        self.views = views

    def panorama(self, scan: str, viewpoint: str) -> Image.Image:
        return stitch_horizon_panorama(self.views, scan, viewpoint)

    def view(self, scan: str, viewpoint: str, view_index: int) -> Image.Image:
        return self.views.view(scan, viewpoint, view_index)

    def close(self) -> None:
        self.views.close()


class CachedImageStore(ImageStore):
    """An LRU cache of decoded images in front of another store.

    Candidates are seen from several nodes and panoramas are re-shown at every step, so an episode
    asks for the same pictures many times; decoding a jpg costs more than the memory to keep it.
    Cached images are returned as copies so a caller that draws on one cannot corrupt the cache.
    """

    def __init__(self, inner: ImageStore, max_items: int = 1024) -> None:
        if max_items < 1:
            raise ValueError(f"max_items must be >= 1, got {max_items}")
        self.inner = inner
        self.max_items = max_items
        self._cache: OrderedDict[tuple, Image.Image] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def _get(self, key: tuple, load: Any) -> Image.Image:
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                self.hits += 1
                return self._cache[key].copy()
        image = load()
        with self._lock:
            self.misses += 1
            self._cache[key] = image
            self._cache.move_to_end(key)
            while len(self._cache) > self.max_items:
                self._cache.popitem(last=False)
        return image.copy()

    def panorama(self, scan: str, viewpoint: str) -> Image.Image:
        return self._get(("pano", scan, viewpoint), lambda: self.inner.panorama(scan, viewpoint))

    def view(self, scan: str, viewpoint: str, view_index: int) -> Image.Image:
        return self._get(("view", scan, viewpoint, int(view_index)),
                         lambda: self.inner.view(scan, viewpoint, view_index))

    def close(self) -> None:
        with self._lock:
            self._cache.clear()
        self.inner.close()


def compose_side_by_side(images: Sequence[Image.Image], height: int | None = None) -> Image.Image:
    """Concatenate images left to right after resizing each to one height (aspect kept).

    A candidate node seen from several visited nodes shows all those views in one image block
    (DESIGN.md §2), so the block must be a single picture. ``height`` defaults to the tallest input,
    so no view loses resolution.
    """
    if not images:
        raise ValueError("compose_side_by_side needs at least one image")
    target_h = height if height is not None else max(img.height for img in images)
    if target_h < 1:
        raise ValueError(f"height must be >= 1, got {target_h}")
    resized = []
    for img in images:
        img = img.convert("RGB")
        if img.height != target_h:
            width = max(1, round(img.width * target_h / img.height))
            img = img.resize((width, target_h), Image.BILINEAR)
        resized.append(img)
    if len(resized) == 1:
        return resized[0]
    canvas = Image.new("RGB", (sum(img.width for img in resized), target_h))
    x = 0
    for img in resized:
        canvas.paste(img, (x, 0))
        x += img.width
    return canvas


def node_image(store: ImageStore, scan: str, spec: Any) -> Image.Image:
    """The image of one prompt node from its spec (``prompt.NodeImage`` or anything shaped like it).

    ``spec.kind == "panorama"``: the panorama of ``spec.viewpoint``; ``"views"``: the discrete views
    ``spec.views = ((from_viewpoint, view_index), ...)`` side by side, in the given (visit) order.
    """
    kind = getattr(spec, "kind", None)
    if kind == "panorama":
        return store.panorama(scan, spec.viewpoint)
    if kind == "views":
        views = tuple(getattr(spec, "views", ()) or ())
        if not views:
            raise ValueError(f"node image of {getattr(spec, 'viewpoint', '?')!r} has kind 'views' but no views")
        return compose_side_by_side([store.view(scan, from_vp, index) for from_vp, index in views])
    raise ValueError(f"node image kind must be 'panorama' or 'views', got {kind!r}")


@dataclass
class ImageStoreConfig:
    """Where the agent's images come from (maps onto the ``image_store`` section of eval configs)."""

    kind: Literal["hdf5", "views", "skybox", "stitched", "skybox_render"] = "views"
    """``hdf5``: the authors' HDF5 view file at ``path`` (panoramas stitched from its views, or read
    from ``skybox_root``); ``views``: MapGPT's view folder at ``path`` (same panorama rule);
    ``skybox``: skybox panoramas under ``path``, discrete views from ``views_path``;
    ``stitched``: views from ``path`` (an HDF5 file by suffix, else a folder), panoramas always stitched;
    ``skybox_render``: a Matterport scans folder at ``path`` (skybox strips or raw ``_sami`` faces),
    discrete views rendered on demand with the camera poses of ``connectivity`` (no MatterSim, no
    pre-rendering), panoramas the skybox strip."""
    path: Path | None = None
    """Required by :func:`open_image_store`: the HDF5 file (``hdf5``), the view folder (``views``,
    ``stitched``) or the skybox root (``skybox``, ``skybox_render``)."""
    views_path: Path | None = None
    """For ``skybox``: the discrete views (HDF5 file by suffix, else a view folder); optional."""
    skybox_root: Path | None = None
    """For ``hdf5`` / ``views``: read panoramas from this skybox root instead of stitching them."""
    skybox_faces: SkyboxFaces = "sides"
    """Skybox panoramas: ``sides`` crops the six-face strip to its four side faces; ``all`` keeps it.
    An authors' ``{vp}_skybox_small_cropped.jpg`` next to the strip is used as-is instead."""
    ext: str = "jpg"
    """File extension of view folders."""
    channel_order: ChannelOrder = "rgb"
    """HDF5 and ``skybox_render`` views: ``bgr-as-stored`` gives the BGR order the authors' checkpoint
    was trained on."""
    connectivity: Path | None = None
    """For ``skybox_render``: the folder of ``{scan}_connectivity.json`` (camera poses), read by the
    harness adapter that opens the store (``harness_adapters.camera_poses.open_image_store``; unset,
    it is ``$TAGAVLM_DATA_DIR/connectivity``)."""
    render_width: int = 640
    render_height: int = 480
    render_vfov: float = 60.0
    """For ``skybox_render``: the camera (pixels, vertical field of view in degrees); the defaults are
    the R2R tools' MatterSim camera."""
    render_cache_viewpoints: int = 8
    """For ``skybox_render``: viewpoints whose cube texture (~19 MB each) and rendered views are kept."""
    render_device: str = "cpu"
    """For ``skybox_render``: torch device of the renderer (``cuda`` renders on the GPU)."""
    cache_size: int = 0
    """Decoded images kept in an LRU cache; 0 disables the cache."""

    def __post_init__(self) -> None:
        if self.kind not in IMAGE_STORE_KINDS:
            raise ValueError(f"kind must be one of {', '.join(IMAGE_STORE_KINDS)}; got {self.kind!r}")
        if self.path is not None:
            self.path = Path(self.path)
        if self.views_path is not None:
            self.views_path = Path(self.views_path)
        if self.skybox_root is not None:
            self.skybox_root = Path(self.skybox_root)
        if self.connectivity is not None:
            self.connectivity = Path(self.connectivity)
            if self.kind != "skybox_render":
                raise ValueError(f"connectivity is only used with kind 'skybox_render' (kind is {self.kind!r})")
        if self.render_width < 1 or self.render_height < 1:
            raise ValueError(f"render_width and render_height must be >= 1, "
                             f"got {self.render_width}x{self.render_height}")
        if not 0.0 < self.render_vfov < 180.0:
            raise ValueError(f"render_vfov must be in (0, 180) degrees, got {self.render_vfov}")
        if self.render_cache_viewpoints < 1:
            raise ValueError(f"render_cache_viewpoints must be >= 1, got {self.render_cache_viewpoints}")
        if self.channel_order not in ("rgb", "bgr-as-stored"):
            raise ValueError(f"channel_order must be 'rgb' or 'bgr-as-stored', got {self.channel_order!r}")
        if not self.ext.lstrip("."):
            raise ValueError("ext must name a file extension such as 'jpg'")
        if self.skybox_faces not in ("sides", "all"):
            raise ValueError(f"skybox_faces must be 'sides' or 'all', got {self.skybox_faces!r}")
        if self.cache_size < 0:
            raise ValueError(f"cache_size must be >= 0, got {self.cache_size}")
        if self.views_path is not None and self.kind != "skybox":
            raise ValueError(f"views_path is only used with kind 'skybox' (kind is {self.kind!r}); use path")
        if self.skybox_root is not None and self.kind not in ("hdf5", "views"):
            raise ValueError(f"skybox_root is only used with kind 'hdf5' or 'views' (kind is {self.kind!r})")
        if self.kind == "hdf5" and self.path is not None and self.path.suffix.lower() not in HDF5_SUFFIXES:
            raise ValueError(f"path must be an HDF5 file ({', '.join(HDF5_SUFFIXES)}) for kind 'hdf5', got {self.path}")


def _open_views(path: Path, cfg: ImageStoreConfig) -> ImageStore:
    if path.suffix.lower() in HDF5_SUFFIXES:
        return HDF5ViewStore(path, channel_order=cfg.channel_order)
    return ViewFolderStore(path, ext=cfg.ext)


def open_image_store(cfg: ImageStoreConfig, poses: PoseSource | None = None) -> ImageStore:
    """Build the store ``cfg`` describes (files are checked now, images are read on demand).

    ``poses``: the camera poses ``kind: skybox_render`` renders with (required there); a harness
    adapter passes them (``harness_adapters.camera_poses.open_image_store`` reads
    ``cfg.connectivity``).
    """
    if cfg.path is None:
        raise ValueError(f"image store path is not set (kind {cfg.kind!r} needs path)")
    if cfg.kind == "skybox_render" and poses is None:
        raise ValueError("image_store kind 'skybox_render' needs camera poses: open it with "
                         "harness_adapters.camera_poses.open_image_store (reads image_store.connectivity) "
                         "or pass poses=")
    store: ImageStore
    if cfg.kind == "hdf5":
        store = HDF5ViewStore(cfg.path, channel_order=cfg.channel_order)
    elif cfg.kind == "views":
        store = ViewFolderStore(cfg.path, ext=cfg.ext)
    elif cfg.kind == "skybox":
        views = _open_views(cfg.views_path, cfg) if cfg.views_path is not None else None
        store = SkyboxPanoramaStore(cfg.path, views=views, faces=cfg.skybox_faces)
    elif cfg.kind == "skybox_render":
        store = SkyboxRenderStore(cfg.path, poses, width=cfg.render_width,
                                  height=cfg.render_height, vfov_deg=cfg.render_vfov, channel_order=cfg.channel_order,
                                  faces=cfg.skybox_faces, cache_viewpoints=cfg.render_cache_viewpoints,
                                  device=cfg.render_device)
    else:
        store = StitchedPanoramaStore(_open_views(cfg.path, cfg))
    if cfg.skybox_root is not None:
        store = SkyboxPanoramaStore(cfg.skybox_root, views=store, faces=cfg.skybox_faces)
    if cfg.cache_size > 0:
        store = CachedImageStore(store, max_items=cfg.cache_size)
    return store


STORE_PATH_FIELDS = ("path", "views_path", "skybox_root", "connectivity")
""":class:`ImageStoreConfig` fields naming a file or folder the store reads (what a config check
names, e.g. ``data.image_store.path``, when one does not exist)."""
