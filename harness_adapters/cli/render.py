"""``tagavlm render-views`` and ``tagavlm downsize-skybox``: MatterSim's images from the Matterport download.

    tagavlm render-views --skyboxes ROOT --data-dir DATA --output OUT [--scans S ...] [--viewpoints VP ...]
                         [--image-format jpg|png] [--size 640x480] [--vfov 60] [--channel-order rgb|bgr]
                         [--workers N] [--device cpu|cuda] [--no-progress]
    tagavlm downsize-skybox --skyboxes ROOT [--scans S ...] [--workers N] [--force] [--no-progress]

``render-views`` renders the 36 discrete views of every viewpoint of the connectivity graphs (all
scans of ``DATA/connectivity/scans.txt`` unless ``--scans``/``--viewpoints`` narrow it) from
``ROOT/{scan}/matterport_skybox_images/`` (the ``_skybox_small.jpg`` strips, or the six raw
``_sami`` faces). ``OUT`` ending in ``.h5``/``.hdf5`` gets the authors' HDF5 layout (one
``(36, H, W, 3)`` uint8 dataset per ``{scan}_{vp}``); any other ``OUT`` the MapGPT folder layout
``OUT/{scan}/{vp}/{view}.{ext}``. It is resumable: run the same command again after a kill and it
finishes the missing viewpoints, ending byte-identical to an uninterrupted run. A run holds an
exclusive lock on ``OUT.lock`` (HDF5) or ``OUT/.tagavlm.lock`` (folders), as ``tagavlm eval`` does;
an unreadable ``OUT.partial`` is started again with a message; a full disk stops the run with one
line naming the file, and nothing half-written is kept as finished.

``downsize-skybox`` makes ``{vp}_skybox_small.jpg`` from the six ``{vp}_skybox{0..5}_sami.jpg`` faces
as MatterSim's ``scripts/downsize_skybox.py`` does (area resize to 512 px, faces side by side, JPEG
quality 95), for every viewpoint whose strip is missing (all with ``--force``).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.image_stores import HDF5_CHANNEL_ORDER_ATTR

HDF5_SUFFIXES = (".h5", ".hdf5")
IMAGE_FORMATS = ("jpg", "png")
CHANNEL_ORDERS = ("rgb", "bgr")
"""``rgb``: true colours. ``bgr``: MatterSim's BGR arrays as stored (the authors' HDF5; their
checkpoint saw BGR read as RGB)."""
DEFAULT_SIZE = "640x480"
DEFAULT_VFOV_DEG = 60.0
VIEW_JPEG_QUALITY = 95
"""JPEG quality of exported views (OpenCV's default, which MapGPT's exported views used). Checked once
against opencv-python 5.1: a view written here is byte-identical to ``cv2.imwrite`` of its BGR array."""
PROGRESS_SUFFIX = ".progress"
"""HDF5 runs: ``OUT.partial.progress`` lists the finished keys, one a line (the resume record)."""
PARTIAL_SUFFIX = ".partial"
"""HDF5 runs write ``OUT.partial`` and rename it to ``OUT`` when every viewpoint is in."""
GIB = 1024 ** 3
MIB = 1024 ** 2
SKYBOX_FACE_PX = 2048
"""Side of Matterport's raw ``_sami`` skybox faces (the small strips hold 512 px faces)."""
MAX_VIEW_SIDE = 2 * SKYBOX_FACE_PX
MAX_VIEW_PIXELS = SKYBOX_FACE_PX * SKYBOX_FACE_PX
"""``--size`` bounds: beyond the faces' resolution a view only interpolates, and the 36 views of a
viewpoint (rendered together, with float intermediates) would need many GiB."""
LOCK_SUFFIX = ".lock"
"""HDF5 runs hold an exclusive lock on ``OUT.lock`` (folder runs on ``OUT/.tagavlm.lock``), as eval does."""
RUN_KIND = "render-views"


# ----------------------------------------------------------------------------- shared


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size: expected WIDTHxHEIGHT such as 640x480, got {text!r}") from None
    if width < 1 or height < 1:
        raise ConfigError(f"--size: width and height must be positive, got {text!r}")
    if max(width, height) > MAX_VIEW_SIDE or width * height > MAX_VIEW_PIXELS:
        from tagavlm_plugin.constants import NUM_VIEWS

        need = NUM_VIEWS * width * height * 3
        raise ConfigError(f"--size: at most {MAX_VIEW_SIDE} px a side and {MAX_VIEW_PIXELS:,} pixels a view, got "
                          f"{text!r} (a viewpoint's {NUM_VIEWS} views are rendered at once: {need / GIB:,.1f} GiB of "
                          f"images alone; the skybox faces hold {SKYBOX_FACE_PX} px, so larger views add no detail)")
    return width, height


def _scans(data_dir: Path, requested: list[str] | None) -> list[str]:
    from harness_adapters.builtin.connectivity import (
        CONNECTIVITY_SUFFIX,
        check_scan_id,
        connectivity_dir,
        read_scan_list,
    )

    scans = requested if requested else read_scan_list(data_dir)
    for scan in requested or ():
        check_scan_id(scan, "--scans")
    for scan in scans:
        path = connectivity_dir(data_dir) / f"{scan}{CONNECTIVITY_SUFFIX}"
        if not path.is_file():
            raise FileNotFoundError(f"connectivity file for scan {scan!r} not found: {path}")
    return scans


@dataclass(frozen=True)
class _Job:
    scan: str
    viewpoint: str
    pose: tuple[float, ...]

    @property
    def key(self) -> str:
        return f"{self.scan}_{self.viewpoint}"


def _jobs(data_dir: Path, skyboxes: Path, scans: list[str], viewpoints: list[str] | None) -> list[_Job]:
    """Every (included) viewpoint of ``scans`` (``--viewpoints`` filters), its skybox checked to exist."""
    from harness_adapters.builtin.connectivity import (
        CONNECTIVITY_SUFFIX,
        check_pose_entry,
        check_unique_ids,
        connectivity_dir,
        is_safe_id,
        read_json_list,
    )
    from tagavlm_plugin.skybox_renderer import detect_skybox_kind

    for vp in viewpoints or ():  # ids become file paths: the eval path's safe-id check
        if not is_safe_id(vp):
            raise ValueError(f"--viewpoints: {vp!r} is not a viewpoint id of letters, digits, '_' and '-' "
                             "(ids become file names; path separators and '..' are refused)")
    wanted = set(viewpoints) if viewpoints else None
    jobs: list[_Job] = []
    for scan in scans:
        path = connectivity_dir(data_dir) / f"{scan}{CONNECTIVITY_SUFFIX}"
        items = read_json_list(path, "viewpoints")
        check_unique_ids(path, [check_pose_entry(path, k, item) for k, item in enumerate(items)])
        for item in items:
            if not item.get("included", True) or (wanted is not None and item["image_id"] not in wanted):
                continue
            jobs.append(_Job(scan, item["image_id"], tuple(float(v) for v in item["pose"])))
    if wanted is not None:
        missing = sorted(wanted - {job.viewpoint for job in jobs})
        if missing:
            raise ValueError(f"--viewpoints: {missing[0]} is not an included viewpoint of scans {', '.join(scans)}")
    if not jobs:
        raise ValueError(f"no viewpoints to render in {connectivity_dir(data_dir)} (scans {', '.join(scans)})")
    for job in jobs:  # fail now, not hours into the run
        detect_skybox_kind(skyboxes, job.scan, job.viewpoint)
    return jobs


def _progress(total: int, initial: int, enabled: bool, unit: str, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit=unit, desc=desc, file=sys.stderr)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """``path`` written whole or not at all (a full disk: one line naming it, no ``.tmp`` left)."""
    from tagavlm_plugin.errors import writing

    tmp = path.with_name(path.name + ".tmp")
    with writing(path, partial=tmp):
        tmp.write_bytes(data)
        os.replace(tmp, path)


class _UserErrorsCross:
    """``func`` in a worker process, a user error re-raised as :class:`WorkerInputError` with its one-line
    message: the parent's CLI can only judge an exception by its type (the worker's traceback is not
    ours), so a deliberate ``ValueError`` there would otherwise read as an internal error."""

    def __init__(self, func: Any) -> None:
        self.func = func

    def __call__(self, job: Any) -> Any:
        from tagavlm_plugin.errors import is_user_error, user_message

        try:
            return self.func(job)
        except Exception as exc:  # noqa: BLE001 - user errors cross as one line; bugs stay as they are
            if is_user_error(exc):
                raise WorkerInputError(user_message(exc)) from None
            raise


class WorkerInputError(ConfigError):
    """A user error raised in a worker process (the same one-line refusal as with one worker)."""


# ----------------------------------------------------------------------------- render-views


@dataclass(frozen=True)
class _RenderSettings:
    skyboxes: str
    width: int
    height: int
    vfov_deg: float
    channel_order: str
    device: str
    output: str
    image_format: str | None
    """``None`` for HDF5 (the worker returns arrays); else the folder layout's extension."""
    threads: int


_WORKER: dict[str, Any] = {}
"""Per-process renderer, built once by :func:`_init_worker` (also used in-process for ``--workers 1``)."""


def _init_worker(settings: _RenderSettings) -> None:
    import math

    import torch

    from tagavlm_plugin.skybox_renderer import Camera, SkyboxRenderer

    if settings.threads > 0:
        torch.set_num_threads(settings.threads)
    camera = Camera(width=settings.width, height=settings.height, vfov=math.radians(settings.vfov_deg))
    _WORKER["settings"] = settings
    _WORKER["renderer"] = SkyboxRenderer(camera, device=settings.device)


def _load_job(job: _Job) -> Any:
    """The viewpoint's cube texture (file read and JPEG decode: host work, thread-safe)."""
    from tagavlm_plugin.skybox_renderer import load_cube_texture

    settings: _RenderSettings = _WORKER["settings"]
    return load_cube_texture(settings.skyboxes, job.scan, job.viewpoint, device=_WORKER["renderer"].device)


def _render_job(job: _Job, texture: Any = None) -> np.ndarray:
    """The 36 views ``(36, H, W, 3)`` uint8 of ``job`` in the settings' channel order."""
    settings: _RenderSettings = _WORKER["settings"]
    texture = _load_job(job) if texture is None else texture
    views = _WORKER["renderer"].render_discrete(texture, job.pose).cpu().numpy()  # (36, H, W, 3) RGB
    return np.ascontiguousarray(views[..., ::-1]) if settings.channel_order == "bgr" else views


def _view_paths(output: Path, job: _Job, ext: str) -> list[Path]:
    from tagavlm_plugin.constants import NUM_VIEWS

    folder = output / job.scan / job.viewpoint
    return [folder / f"{index}.{ext}" for index in range(NUM_VIEWS)]


def _encode(image: np.ndarray, ext: str) -> bytes:
    import io

    from PIL import Image

    buffer = io.BytesIO()
    if ext == "jpg":
        Image.fromarray(image, mode="RGB").save(buffer, format="JPEG", quality=VIEW_JPEG_QUALITY)
    else:
        Image.fromarray(image, mode="RGB").save(buffer, format="PNG")
    return buffer.getvalue()


def _folder_job(job: _Job, texture: Any = None) -> str:
    """Render one viewpoint and write its missing view files (each atomically); returns the key."""
    settings: _RenderSettings = _WORKER["settings"]
    paths = _view_paths(Path(settings.output), job, settings.image_format or "jpg")
    views = _render_job(job, texture)
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    for image, path in zip(views, paths):
        if not path.is_file():
            _atomic_write_bytes(path, _encode(image, settings.image_format or "jpg"))
    return job.key


def _hdf5_job(job: _Job, texture: Any = None) -> tuple[str, np.ndarray]:
    return job.key, _render_job(job, texture)


PREFETCH = 2
"""In-process runs decode this many viewpoints ahead on a thread (PIL releases the GIL while it
decodes), so the next strip's decode overlaps this one's rendering and writing."""


def _map(func: Any, jobs: list[_Job], settings: _RenderSettings, workers: int) -> Iterator[Any]:
    """``func`` over ``jobs``: in this process for one worker (in order, textures decoded ahead on a
    thread), else a process pool (completion order)."""
    if workers <= 1:
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        _init_worker(settings)
        with ThreadPoolExecutor(1, thread_name_prefix="render-views-decode") as pool:
            pending: deque = deque()
            for job in jobs:
                pending.append((job, pool.submit(_load_job, job)))
                if len(pending) > PREFETCH:
                    done, texture = pending.popleft()
                    yield func(done, texture.result())
            while pending:
                done, texture = pending.popleft()
                yield func(done, texture.result())
        return
    import multiprocessing

    context = multiprocessing.get_context("spawn")  # torch is not fork-safe once its threads started
    with context.Pool(workers, initializer=_init_worker, initargs=(settings,)) as pool:
        yield from pool.imap_unordered(_UserErrorsCross(func), jobs)


def _size_line(jobs: list[_Job], width: int, height: int, layout: str) -> str:
    from tagavlm_plugin.constants import NUM_VIEWS

    images = len(jobs) * NUM_VIEWS
    raw = images * width * height * 3
    scans = len({job.scan for job in jobs})
    size = f"{raw / GIB:,.1f} GiB" if raw >= GIB else f"{raw / MIB:,.1f} MiB"
    line = (f"render-views: {len(jobs):,} viewpoints in {scans} scans x {NUM_VIEWS} views = {images:,} images "
            f"at {width}x{height}; uncompressed {size}")
    if layout == "hdf5":
        return line + " (the HDF5 file's size)"
    return line + f" ({layout} files are smaller)"


def _run_folder(jobs: list[_Job], settings: _RenderSettings, workers: int, progress: bool) -> int:
    output, ext = Path(settings.output), settings.image_format or "jpg"
    todo = [job for job in jobs if not all(path.is_file() for path in _view_paths(output, job, ext))]
    with _progress(len(jobs), len(jobs) - len(todo), progress, "vp", "render-views") as bar:
        for _ in _map(_folder_job, todo, settings, workers):
            bar.update(1)
    return len(todo)


def _create_hdf5_layout(path: Path, jobs: list[_Job], width: int, height: int, channel_order: str) -> None:
    """All datasets created up front (contiguous, space allocated now, no timestamps), then closed.

    Afterwards only dataset bytes at fixed offsets are written, in any order, so a resumed run
    overwrites a half-written dataset in place and ends byte-identical to an uninterrupted one.
    """
    import h5py

    from tagavlm_plugin.constants import NUM_VIEWS
    from tagavlm_plugin.errors import writing

    tmp = path.with_name(path.name + ".tmp")
    shape = (NUM_VIEWS, height, width, 3)
    with writing(path, partial=tmp), h5py.File(tmp, "w") as handle:
        handle.attrs[HDF5_CHANNEL_ORDER_ATTR] = channel_order
        for job in jobs:
            dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
            dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
            dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
            dcpl.set_obj_track_times(False)
            space = h5py.h5s.create_simple(shape)
            h5py.h5d.create(handle.id, job.key.encode(), h5py.h5t.STD_U8LE, space, dcpl=dcpl)
    os.replace(tmp, path)


def _run_hdf5(jobs: list[_Job], settings: _RenderSettings, workers: int, progress: bool) -> int:
    import h5py

    from harness_adapters.builtin.evaluate import AppendLog
    from tagavlm_plugin.constants import NUM_VIEWS
    from tagavlm_plugin.errors import writing

    output = Path(settings.output)
    partial = output.with_name(output.name + PARTIAL_SUFFIX)
    record = partial.with_name(partial.name + PROGRESS_SUFFIX)
    keys = [job.key for job in jobs]
    if partial.is_file():
        layout = _read_partial_layout(partial)
        if layout is None:  # not readable as HDF5 (cut short, overwritten): its records mean nothing
            print(f"render-views: {partial} is damaged (not a readable HDF5 file); starting it again",
                  file=sys.stderr, flush=True)
            partial.unlink()
    if not partial.is_file():
        record.unlink(missing_ok=True)
        _create_hdf5_layout(partial, jobs, settings.width, settings.height, settings.channel_order)
        layout = _read_partial_layout(partial)
    stored_keys, order, shapes = layout
    if stored_keys != set(keys) or order != settings.channel_order or \
            shapes != {(NUM_VIEWS, settings.height, settings.width, 3)}:
        raise ConfigError(f"{partial}: an unfinished run with other viewpoints, size or channel order; "
                          "rerun it with its own flags or delete it (and its .progress file)")
    done = _finished_keys(record)
    todo = [job for job in jobs if job.key not in done]
    with _progress(len(jobs), len(jobs) - len(todo), progress, "vp", "render-views") as bar, \
            h5py.File(partial, "r+") as handle, AppendLog(record) as log:
        for key, views in _map(_hdf5_job, todo, settings, workers):
            with writing(partial):  # a viewpoint is recorded as finished only once its bytes are in
                handle[key].write_direct(views)
                handle.flush()
            log.append(key + "\n")
            bar.update(1)
    os.replace(partial, output)
    record.unlink(missing_ok=True)
    return len(todo)


def _read_partial_layout(partial: Path) -> tuple[set[str], Any, set[tuple]] | None:
    """(keys, channel order, dataset shapes) of an unfinished HDF5 file; ``None`` when h5py cannot read it."""
    import h5py

    try:
        with h5py.File(partial, "r") as handle:
            keys = set(handle.keys())
            return keys, handle.attrs.get(HDF5_CHANNEL_ORDER_ATTR), {handle[key].shape for key in keys}
    except (OSError, KeyError, ValueError):
        return None


def _finished_keys(record: Path) -> set[str]:
    """Keys of the progress record, only whole lines (a line torn by a kill or a full disk is not a key)."""
    if not record.is_file():
        return set()
    text = record.read_text(encoding="utf-8")
    lines = text.split("\n")
    return {line.strip() for line in lines[:-1] if line.strip()}


@contextlib.contextmanager
def _render_lock(output: Path, is_hdf5: bool) -> Iterator[None]:
    """An exclusive lock for the run, as eval's (:func:`run_folder.lock_file`): a second process
    rendering into the same ``OUT`` is refused with the holder's PID instead of corrupting it."""
    from harness_adapters.builtin.run_folder import LOCK_FILENAME, lock_file

    if is_hdf5:
        output.parent.mkdir(parents=True, exist_ok=True)
        lock_path = output.with_name(output.name + LOCK_SUFFIX)
    else:
        output.mkdir(parents=True, exist_ok=True)
        lock_path = output / LOCK_FILENAME
    fd = lock_file(lock_path, RUN_KIND, "--output")
    try:
        yield
    finally:
        os.ftruncate(fd, 0)
        os.close(fd)
        if is_hdf5 and output.exists():
            lock_path.unlink(missing_ok=True)  # finished: nothing left to protect next to OUT


def run_render_views(args: argparse.Namespace) -> int:
    skyboxes, data_dir, output = Path(args.skyboxes), Path(args.data_dir), Path(args.output)
    if not skyboxes.is_dir():
        raise FileNotFoundError(f"--skyboxes: folder not found: {skyboxes}")
    if not (data_dir / "connectivity").is_dir():
        raise FileNotFoundError(f"--data-dir: {data_dir / 'connectivity'} not found")
    width, height = _parse_size(args.size)
    if not 0.0 < args.vfov < 180.0:
        raise ConfigError(f"--vfov: must be in (0, 180) degrees, got {args.vfov}")
    if args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    is_hdf5 = output.suffix.lower() in HDF5_SUFFIXES
    if is_hdf5 and output.exists():
        raise ConfigError(f"--output: {output} already exists (a finished run); delete it to render again")
    if not is_hdf5 and output.exists() and not output.is_dir():
        raise ConfigError(f"--output: {output} exists and is not a folder")
    jobs = _jobs(data_dir, skyboxes, _scans(data_dir, args.scans), args.viewpoints)
    threads = 1 if args.workers > 1 else 0
    settings = _RenderSettings(str(skyboxes), width, height, float(args.vfov), args.channel_order, args.device,
                               str(output), None if is_hdf5 else args.image_format, threads)
    print(_size_line(jobs, width, height, "hdf5" if is_hdf5 else args.image_format), flush=True)
    with _render_lock(output, is_hdf5):
        rendered = _run_hdf5(jobs, settings, args.workers, args.progress) if is_hdf5 else \
            _run_folder(jobs, settings, args.workers, args.progress)
    print(f"render-views: rendered {rendered:,} viewpoints ({len(jobs) - rendered:,} already done) -> {output}")
    return 0


# ----------------------------------------------------------------------------- downsize-skybox


def _sami_viewpoints(folder: Path) -> list[str]:
    from tagavlm_plugin.skybox_renderer import SAMI_TEMPLATE

    first = SAMI_TEMPLATE.format(vp="", k=0)  # "_skybox0_sami.jpg"
    return sorted(path.name[:-len(first)] for path in folder.glob(f"*{first}"))


def _downsize_job(job: tuple[str, str, str]) -> str:
    from tagavlm_plugin.errors import writing
    from tagavlm_plugin.skybox_renderer import faces_to_strip, load_sami_faces, small_strip_path, write_strip_jpeg

    root, scan, viewpoint = job
    target = small_strip_path(root, scan, viewpoint)
    strip = faces_to_strip(load_sami_faces(root, scan, viewpoint))
    # write_strip_jpeg writes TARGET.tmp and renames it: on a full disk the strip is not left half-written.
    with writing(target, partial=target.with_name(target.name + ".tmp")):
        write_strip_jpeg(strip, target)
    return viewpoint


def run_downsize_skybox(args: argparse.Namespace) -> int:
    from tagavlm_plugin.skybox_renderer import SKYBOX_SUBDIR, sami_face_paths, small_strip_path

    root = Path(args.skyboxes)
    if not root.is_dir():
        raise FileNotFoundError(f"--skyboxes: folder not found: {root}")
    from harness_adapters.builtin.connectivity import check_scan_id

    for scan in args.scans or ():
        check_scan_id(scan, "--scans")
    scans = args.scans or sorted(p.name for p in root.iterdir() if (p / SKYBOX_SUBDIR).is_dir())
    jobs = []
    for scan in scans:
        folder = root / scan / SKYBOX_SUBDIR
        if not folder.is_dir():
            raise FileNotFoundError(f"--scans: {folder} not found")
        for viewpoint in _sami_viewpoints(folder):
            missing = [path for path in sami_face_paths(root, scan, viewpoint) if not path.is_file()]
            if missing:
                raise FileNotFoundError(f"skybox face not found: {missing[0]}")
            if args.force or not small_strip_path(root, scan, viewpoint).is_file():
                jobs.append((str(root), scan, viewpoint))
    print(f"downsize-skybox: {len(jobs):,} viewpoints in {len(scans)} scans to write", flush=True)
    with _progress(len(jobs), 0, args.progress, "vp", "downsize-skybox") as bar:
        if args.workers <= 1:
            for job in jobs:
                _downsize_job(job)
                bar.update(1)
        else:
            import multiprocessing

            with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
                for _ in pool.imap_unordered(_UserErrorsCross(_downsize_job), jobs):
                    bar.update(1)
    print(f"downsize-skybox: wrote {len(jobs):,} _skybox_small.jpg strips under {root}")
    return 0


# ----------------------------------------------------------------------------- parsers


def add_render_views_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("render-views", help="render the 36 discrete views of every viewpoint "
                                   "from the Matterport skyboxes (HDF5 or MapGPT folders)",
                                   description=__doc__.split("\n\n")[2] if __doc__ else None)
    parser.add_argument("--skyboxes", required=True, help="Matterport scans folder ({scan}/matterport_skybox_images/)")
    parser.add_argument("--data-dir", required=True, help="folder with connectivity/ (poses, viewpoint lists)")
    parser.add_argument("--output", required=True, help="OUT.h5 (authors' HDF5 layout) or a folder (MapGPT layout)")
    parser.add_argument("--scans", nargs="+", default=None, help="only these scans (default: scans.txt)")
    parser.add_argument("--viewpoints", nargs="+", default=None, help="only these viewpoints")
    parser.add_argument("--image-format", choices=IMAGE_FORMATS, default="jpg", help="folder layout's files")
    parser.add_argument("--size", default=DEFAULT_SIZE,
                        help=f"WIDTHxHEIGHT (default 640x480; at most {MAX_VIEW_SIDE} a side and "
                             f"{MAX_VIEW_PIXELS:,} pixels)")
    parser.add_argument("--vfov", type=float, default=DEFAULT_VFOV_DEG, help="vertical field of view, degrees")
    parser.add_argument("--channel-order", choices=CHANNEL_ORDERS, default="rgb",
                        help="rgb (true colours) or bgr (MatterSim's arrays as the authors stored them)")
    parser.add_argument("--workers", type=int, default=1,
                        help="render processes (default 1, which renders on every core; more speed up the "
                             "jpg/png layouts, whose encoding is single-threaded, not the .h5 layout)")
    parser.add_argument("--device", default="cpu", help="torch device of the renderer (cpu, cuda)")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    parser.set_defaults(func=run_render_views)


def add_downsize_skybox_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("downsize-skybox", help="make {vp}_skybox_small.jpg from the six raw "
                                   "_sami faces, as MatterSim's downsize_skybox.py does",
                                   description=__doc__.split("\n\n")[3] if __doc__ else None)
    parser.add_argument("--skyboxes", required=True, help="Matterport scans folder ({scan}/matterport_skybox_images/)")
    parser.add_argument("--scans", nargs="+", default=None, help="only these scans (default: every scan folder)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    parser.add_argument("--force", action="store_true", help="rewrite strips that already exist")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    parser.set_defaults(func=run_downsize_skybox)

