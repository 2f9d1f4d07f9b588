"""The synthetic house world written in the real R2R / Matterport formats.

``generate_world(out_dir, WorldConfig(...))`` writes::

    out_dir/connectivity/{scan}_connectivity.json   MatterSim connectivity (pose, included, ...)
    out_dir/connectivity/scans.txt
    out_dir/r2r/R2R_{train,val_seen,val_unseen}.json
    out_dir/images/{scan}/{vp}/{view_index}.{ext}              36 views (MapGPT layout)
    out_dir/images/{scan}/matterport_skybox_images/{vp}_skybox_small.jpg   6-face skyboxes
    out_dir/world.json                                          floor plans + the config (plots, caching)

so the built-in harness, the image stores, SAP training and the agent all run on it unchanged.
``train`` and ``val_seen`` use the same houses with disjoint paths, ``val_unseen`` new houses.
Every path is the unique shortest path between its ends (so the ``shortest`` agent reproduces it)
and has ``WorldConfig.path_nodes`` nodes (4–7; R2R's have 5–7). The whole world is a pure function of
``WorldConfig`` (one seed): the same config writes byte-identical files.

    python -m harness_adapters.synthetic /tmp/world --houses 12
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import networkx as nx
import numpy as np
from PIL import Image

from tagavlm_plugin.constants import NUM_VIEWS
from tagavlm_plugin.image_stores import SKYBOX_SUBDIR, SKYBOX_SUFFIX, ImageStoreConfig
from tagavlm_plugin.progress import ProgressLines

from .instructions import path_instructions
from .layout import CAMERA_HEIGHT_M, House, generate_house
from .render import RenderConfig, build_scene, render_skybox, render_views

SPLITS = ("train", "val_seen", "val_unseen")
"""Annotation files written (R2R's test split has no ground truth, so none is generated)."""
INSTRUCTIONS_PER_PATH = 3
"""R2R has three instructions per path."""
WORLD_FORMAT_VERSION = 2
"""Bumped when the generator's output changes for the same config (invalidates cached worlds)."""
PATH_TIE_MARGIN_M = 0.05
"""A path is kept only if every other route between its ends is longer by at least this, so
float32 positions in the harness cannot make a different route the shortest."""
PANORAMA_JPEG_QUALITY = 95
"""Quality of the skybox-layout panorama jpgs."""
_VIEW_SAVE_OPTIONS: dict[str, dict] = {"png": {"compress_level": 1}, "jpg": {}}
"""Encoder options of the discrete views: png is lossless at any level, and level 1 writes about
three times faster than the default 6 (world generation is a large part of ``make demo``)."""
SAMPLE_TRIES_PER_PATH = 50
"""Random (start, goal) draws per wanted path before a house is declared too small."""


@dataclass(frozen=True)
class WorldConfig:
    """Size and randomness of a synthetic world (every field changes the generated files)."""

    seed: int = 0
    """Master seed; house ``k`` draws from ``numpy.random.default_rng([seed, k])``."""
    seen_houses: int = 8
    """Houses of ``train`` and ``val_seen``."""
    unseen_houses: int = 4
    """Houses of ``val_unseen`` only."""
    train_paths_per_house: int = 12
    """Paths per seen house in ``train`` (each with 3 instructions)."""
    val_paths_per_house: int = 4
    """Paths per house in ``val_seen`` (seen houses) and ``val_unseen`` (unseen houses)."""
    rooms_per_house: tuple[int, int] = (5, 7)
    """Inclusive range of rooms per house."""
    grid: tuple[int, int] = (3, 3)
    """Rows × columns of the grid the rooms occupy (rooms ≤ rows·cols)."""
    room_size_m: tuple[float, float] = (3.2, 5.6)
    """Range of room widths and depths in metres."""
    landmarks_per_room: tuple[int, int] = (1, 2)
    """Inclusive range of landmark objects per room."""
    extra_door_prob: float = 0.25
    """Chance of a door on a shared wall beyond the spanning tree (creates loops)."""
    diagonal_edges: bool = False
    """Also connect diagonal neighbours of a room's viewpoint grid (``layout.generate_house``). Off,
    a node's candidates inside a room are ~90 degrees apart and a doorway is in the view towards one
    of them; on, 45-degree neighbours often share it, and the moves inside a room become much
    harder to tell apart from the images (`docs/demo_findings.md` has the numbers)."""
    excluded_viewpoints_per_house: int = 1
    """Viewpoints with ``included = false`` (not navigable, like some Matterport sweeps)."""
    path_nodes: tuple[int, int] = (4, 7)
    """Inclusive range of viewpoints per path. R2R's paths have 5–7 (4–6 edges: 99% of ``R2R_train`` and
    ``R2R_val_unseen``); the default also draws 4-node paths (30% of the demo's). `docs/demo_findings.md`
    has the numbers of a 5–7 world."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """Image sizes and camera optics."""
    image_ext: str = "png"
    """Format of the discrete views: ``png`` (lossless, exact colours) or ``jpg`` (smaller)."""

    def __post_init__(self) -> None:
        if self.seen_houses < 1 or self.unseen_houses < 1:
            raise ValueError("seen_houses and unseen_houses must be >= 1")
        if self.train_paths_per_house < 1 or self.val_paths_per_house < 1:
            raise ValueError("train_paths_per_house and val_paths_per_house must be >= 1")
        lo, hi = self.rooms_per_house
        if not 2 <= lo <= hi <= self.grid[0] * self.grid[1]:
            raise ValueError(f"rooms_per_house={self.rooms_per_house} must satisfy 2 <= lo <= hi <= grid cells")
        if not 3.0 <= self.room_size_m[0] <= self.room_size_m[1]:
            raise ValueError(f"room_size_m={self.room_size_m}: rooms must be at least 3 m wide (doors need room)")
        if not 2 <= self.path_nodes[0] <= self.path_nodes[1]:
            raise ValueError(f"path_nodes={self.path_nodes} must satisfy 2 <= lo <= hi")
        if not 0.0 <= self.extra_door_prob <= 1.0:
            raise ValueError(f"extra_door_prob={self.extra_door_prob} must be in [0, 1]")
        if self.landmarks_per_room[0] < 0 or self.landmarks_per_room[0] > self.landmarks_per_room[1]:
            raise ValueError(f"landmarks_per_room={self.landmarks_per_room} must satisfy 0 <= lo <= hi")
        if self.image_ext not in ("png", "jpg"):
            raise ValueError(f"image_ext must be 'png' or 'jpg', got {self.image_ext!r}")

    def fingerprint(self) -> str:
        """A hash of the config and the generator version (the cache key of a written world)."""
        payload = json.dumps({"version": WORLD_FORMAT_VERSION, "config": asdict(self)}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class WorldInfo:
    """Where a generated world lives and what is in it."""

    root: Path
    scans: dict[str, tuple[str, ...]]
    """Scans per split (``train`` and ``val_seen`` share theirs)."""
    num_paths: dict[str, int]
    num_viewpoints: int
    fingerprint: str
    image_ext: str

    @property
    def connectivity_dir(self) -> Path:
        return self.root / "connectivity"

    @property
    def r2r_dir(self) -> Path:
        return self.root / "r2r"

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    def annotation_file(self, split: str) -> Path:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return self.r2r_dir / f"R2R_{split}.json"

    def image_store_config(self, cache_size: int = 0) -> ImageStoreConfig:
        """Skybox panoramas with the discrete views of the same folder (what the agent reads)."""
        return ImageStoreConfig(kind="skybox", path=self.images_dir, views_path=self.images_dir,
                                ext=self.image_ext, cache_size=cache_size)


def _scan_name(seed: int, index: int) -> str:
    # 11 characters like Matterport scan ids, readable, and distinct per seed
    return f"syn{seed % 1000:03d}h{index:04d}"


def _connectivity(house: House) -> list[dict]:
    """MatterSim connectivity entries: list position = viewpoint index (edges are symmetric)."""
    n = len(house.viewpoints)
    unobstructed = [[False] * n for _ in range(n)]
    for i, j in house.edges:
        unobstructed[i][j] = unobstructed[j][i] = True
    entries = []
    for vp in house.viewpoints:
        visible = [unobstructed[vp.index][o.index] or (o.room == vp.room and o.index != vp.index)
                   for o in house.viewpoints]
        pose = [1.0, 0.0, 0.0, vp.x, 0.0, 1.0, 0.0, vp.y, 0.0, 0.0, 1.0, CAMERA_HEIGHT_M, 0.0, 0.0, 0.0, 1.0]
        entries.append({
            "image_id": vp.image_id,
            "pose": pose,
            "included": vp.included,
            "visible": visible,
            "unobstructed": unobstructed[vp.index],
            "height": CAMERA_HEIGHT_M,
        })
    return entries


def _path_length(graph: nx.Graph, path: list[str]) -> float:
    return sum(graph[a][b]["weight"] for a, b in zip(path[:-1], path[1:]))


def _unique_shortest(graph: nx.Graph, start: str, goal: str) -> list[str] | None:
    """The shortest path if no other simple path comes within ``PATH_TIE_MARGIN_M`` of it."""
    routes = nx.shortest_simple_paths(graph, start, goal, weight="weight")
    best = next(routes)
    runner_up = next(routes, None)
    if runner_up is not None and _path_length(graph, runner_up) - _path_length(graph, best) < PATH_TIE_MARGIN_M:
        return None
    return best


def _sample_paths(house: House, rng: np.random.Generator, count: int, nodes: tuple[int, int],
                  taken: set[tuple[str, str]]) -> list[list[str]]:
    """``count`` unique-shortest paths of ``nodes`` viewpoints with (start, goal) not in ``taken``."""
    graph = house.nav_graph()
    ids = sorted(graph.nodes)
    paths: list[list[str]] = []
    for _ in range(count * SAMPLE_TRIES_PER_PATH):
        if len(paths) == count:
            break
        start = ids[int(rng.integers(len(ids)))]
        lengths = nx.single_source_dijkstra_path(graph, start, weight="weight")
        goals = sorted(g for g, p in lengths.items() if nodes[0] <= len(p) <= nodes[1] and (start, g) not in taken)
        if not goals:
            continue
        goal = goals[int(rng.integers(len(goals)))]
        path = _unique_shortest(graph, start, goal)
        if path is None:
            continue
        taken.add((start, goal))
        paths.append(path)
    if len(paths) < count:
        raise RuntimeError(
            f"house {house.scan}: found only {len(paths)} of {count} paths with {nodes[0]}-{nodes[1]} nodes; "
            "use more rooms_per_house or fewer paths per house"
        )
    return paths


def _write_json(path: Path, data: object) -> None:
    path.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n", encoding="utf-8")


def _house_record(house: House) -> dict:
    """The floor plan in plain JSON (for top-down plots and tests)."""
    return {
        "rooms": [asdict(r) for r in house.rooms],
        "doors": [asdict(d) for d in house.doors],
        "landmarks": [asdict(lm) | {"name": lm.name} for lm in house.landmarks],
        "viewpoints": [asdict(vp) for vp in house.viewpoints],
    }


def _write_images(house: House, images_dir: Path, cfg: WorldConfig) -> None:
    scene = build_scene(house)
    scan_dir = images_dir / house.scan
    sky_dir = scan_dir / SKYBOX_SUBDIR
    sky_dir.mkdir(parents=True, exist_ok=True)
    for vp in house.viewpoints:
        views = render_views(scene, vp, cfg.render)  # (36, H, W, 3)
        vp_dir = scan_dir / vp.image_id
        vp_dir.mkdir(parents=True, exist_ok=True)
        for ix in range(NUM_VIEWS):
            Image.fromarray(views[ix]).save(vp_dir / f"{ix}.{cfg.image_ext}", **_VIEW_SAVE_OPTIONS[cfg.image_ext])
        pano = render_skybox(scene, vp, cfg.render)  # (S, 6·S, 3)
        Image.fromarray(pano).save(sky_dir / f"{vp.image_id}{SKYBOX_SUFFIX}", quality=PANORAMA_JPEG_QUALITY)


def build_house(cfg: WorldConfig, index: int) -> tuple[House, np.random.Generator]:
    """House ``index`` of the world and the generator positioned after it (paths draw from it)."""
    rng = np.random.default_rng([cfg.seed, index])
    n_rooms = int(rng.integers(cfg.rooms_per_house[0], cfg.rooms_per_house[1] + 1))
    house = generate_house(
        rng, _scan_name(cfg.seed, index), n_rooms=n_rooms, grid=cfg.grid, room_size_m=cfg.room_size_m,
        landmarks_per_room=cfg.landmarks_per_room, extra_door_prob=cfg.extra_door_prob,
        excluded_viewpoints=cfg.excluded_viewpoints_per_house, id_salt=cfg.seed,
        diagonal_edges=cfg.diagonal_edges,
    )
    return house, rng


def _render_house(job: tuple[WorldConfig, int, str]) -> None:
    """Worker entry: rebuild house ``index`` from the config (cheap, deterministic) and render it."""
    cfg, index, images_dir = job
    house, _ = build_house(cfg, index)
    _write_images(house, Path(images_dir), cfg)


def generate_world(out_dir: str | os.PathLike, cfg: WorldConfig | None = None, *, images: bool = True,
                   workers: int = 1, progress: Callable[[int, int], None] | None = None) -> WorldInfo:
    """Write the world described by ``cfg`` under ``out_dir`` (see the module docstring).

    ``images=False`` skips rendering (connectivity and annotations only, for fast graph tests).
    ``workers > 1`` renders houses in that many processes; the files are the same either way,
    because every house is a function of ``(seed, index)`` alone. ``progress(done, total)`` is
    called after each house is rendered (rendering is nearly all of the time).
    """
    cfg = cfg or WorldConfig()
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    root = Path(out_dir)
    conn_dir, r2r_dir, images_dir = root / "connectivity", root / "r2r", root / "images"
    for d in (conn_dir, r2r_dir, images_dir):
        d.mkdir(parents=True, exist_ok=True)

    n_seen = cfg.seen_houses
    annotations: dict[str, list[dict]] = {split: [] for split in SPLITS}
    scans: dict[str, list[str]] = {split: [] for split in SPLITS}
    records: dict[str, dict] = {}
    num_viewpoints = 0
    path_id = 0
    for index in range(cfg.seen_houses + cfg.unseen_houses):
        house, rng = build_house(cfg, index)
        num_viewpoints += len(house.viewpoints)
        _write_json(conn_dir / f"{house.scan}_connectivity.json", _connectivity(house))
        records[house.scan] = _house_record(house)
        taken: set[tuple[str, str]] = set()
        if index < n_seen:
            wanted = (("train", cfg.train_paths_per_house), ("val_seen", cfg.val_paths_per_house))
        else:
            wanted = (("val_unseen", cfg.val_paths_per_house),)
        graph = house.nav_graph()
        for split, count in wanted:
            scans[split].append(house.scan)
            for path in _sample_paths(house, rng, count, cfg.path_nodes, taken):
                annotations[split].append({
                    "distance": round(_path_length(graph, path), 4),
                    "scan": house.scan,
                    "path_id": path_id,
                    "path": path,
                    "heading": round(float(rng.uniform(0.0, 2 * math.pi)), 4),
                    "instructions": path_instructions(house, path, rng, INSTRUCTIONS_PER_PATH),
                })
                path_id += 1

    if images:
        jobs = [(cfg, index, str(images_dir)) for index in range(cfg.seen_houses + cfg.unseen_houses)]
        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=workers) as pool:
                for done, _ in enumerate(pool.map(_render_house, jobs), start=1):  # in order, as each finishes
                    if progress is not None:
                        progress(done, len(jobs))
        else:
            for done, job in enumerate(jobs, start=1):
                _render_house(job)
                if progress is not None:
                    progress(done, len(jobs))

    all_scans = [s for split in ("train", "val_unseen") for s in scans[split]]
    (conn_dir / "scans.txt").write_text("".join(f"{s}\n" for s in all_scans), encoding="utf-8")
    for split in SPLITS:
        _write_json(r2r_dir / f"R2R_{split}.json", annotations[split])
    info = WorldInfo(
        root=root, scans={k: tuple(v) for k, v in scans.items()},
        num_paths={k: len(v) for k, v in annotations.items()}, num_viewpoints=num_viewpoints,
        fingerprint=cfg.fingerprint(), image_ext=cfg.image_ext,
    )
    _write_json(root / "world.json", {
        "fingerprint": info.fingerprint, "images": images, "config": asdict(cfg),
        "scans": info.scans, "num_paths": info.num_paths, "num_viewpoints": num_viewpoints, "houses": records,
    })
    return info


def load_world(out_dir: str | os.PathLike) -> WorldInfo:
    """The :class:`WorldInfo` of a world written by :func:`generate_world`."""
    meta_path = Path(out_dir) / "world.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"no synthetic world at {out_dir} (missing {meta_path}); run generate_world")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    return WorldInfo(
        root=Path(out_dir), scans={k: tuple(v) for k, v in meta["scans"].items()},
        num_paths=dict(meta["num_paths"]), num_viewpoints=int(meta["num_viewpoints"]),
        fingerprint=meta["fingerprint"], image_ext=meta["config"]["image_ext"],
    )


def ensure_world(out_dir: str | os.PathLike, cfg: WorldConfig | None = None, workers: int = 1,
                 progress: Callable[[int, int], None] | None = None) -> WorldInfo:
    """Reuse the world in ``out_dir`` when it was generated (with images) from the same config,
    else generate it (``progress``: as :func:`generate_world`'s); the demo calls this so a second
    run skips generation."""
    cfg = cfg or WorldConfig()
    meta_path = Path(out_dir) / "world.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if meta.get("fingerprint") == cfg.fingerprint() and meta.get("images"):
            return load_world(out_dir)
    return generate_world(out_dir, cfg, workers=workers, progress=progress)


def export_hdf5_views(out_dir: str | os.PathLike, h5_path: str | os.PathLike) -> Path:
    """Write the world's views in the TagaVLM authors' HDF5 layout and return its path.

    One ``uint8 (36, H, W, 3)`` dataset per ``"{scan}_{vp}"``, stored BGR like theirs, so the
    ``hdf5`` image store (and a checkpoint's ``bgr-as-stored`` channel order) can be exercised on
    the synthetic world. ``h5py`` is imported here, it is an optional dependency.
    """
    import h5py

    from tagavlm_plugin.image_stores import ViewFolderStore

    info = load_world(out_dir)
    views = ViewFolderStore(info.images_dir, ext=info.image_ext)
    target = Path(h5_path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(target, "w") as fh:
        for scan in sorted(set(info.scans["train"]) | set(info.scans["val_unseen"])):
            entries = json.loads((info.connectivity_dir / f"{scan}_connectivity.json").read_text(encoding="utf-8"))
            for entry in entries:
                vp = entry["image_id"]
                rgb = np.stack([np.asarray(views.view(scan, vp, ix)) for ix in range(NUM_VIEWS)])  # (36, H, W, 3)
                fh.create_dataset(f"{scan}_{vp}", data=rgb[..., ::-1])  # RGB -> BGR as stored by the authors
    return target


def house_records(out_dir: str | os.PathLike) -> dict[str, dict]:
    """Floor plans per scan from ``world.json`` (rooms, doors, landmarks, viewpoints)."""
    meta_path = Path(out_dir) / "world.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"no synthetic world at {out_dir} (missing {meta_path})")
    return json.loads(meta_path.read_text(encoding="utf-8"))["houses"]


def main(argv: Iterable[str] | None = None) -> None:
    """Command line entry (``python -m harness_adapters.synthetic``)."""
    parser = argparse.ArgumentParser(description="Generate the synthetic R2R-format house world.")
    parser.add_argument("out_dir")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--houses", type=int, default=12, help="total houses (a third unseen)")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes")
    args = parser.parse_args(list(argv) if argv is not None else None)
    unseen = max(1, args.houses // 3)
    cfg = WorldConfig(seed=args.seed, seen_houses=max(1, args.houses - unseen), unseen_houses=unseen)
    lines = ProgressLines("world", cfg.seen_houses + cfg.unseen_houses, unit="house")  # stdout not a terminal
    info = generate_world(args.out_dir, cfg, workers=args.workers, progress=lambda done, _: lines.update(done))
    print(f"wrote {info.num_viewpoints} viewpoints, paths {info.num_paths} to {info.root}")
