"""Matterport3D connectivity files → navigation graphs, exactly as DUET's ``load_nav_graphs``.

One ``{scan}_connectivity.json`` per scan lists every panorama viewpoint with its camera ``pose``
(row-major 4x4; position = ``pose[3], pose[7], pose[11]``, metres, z up), ``included`` and
``unobstructed``. DUET adds the undirected edge (i, j) when ``i.included and unobstructed[j] and
j.included`` with the 3-D Euclidean distance (float64, from the JSON values) as weight; we do the
same so that shortest paths (networkx Dijkstra, same tie-breaking) and distances match DUET's
``env.shortest_paths`` / ``env.shortest_distances`` bit for bit.

Positions used for angles (candidate headings, ``navigableLocations``) are float32, because
MatterSim stores viewpoint positions as ``float`` and computes its relative angles from them.

DUET's ``load_nav_graphs`` reads only row ``i`` of ``unobstructed`` when it adds the edges of
viewpoint ``i`` to an undirected graph, so an asymmetric matrix gives an edge when *either* side is
open. We keep that (results must match DUET's) and warn once per scan file with the count of
one-sided pairs (:class:`AsymmetricConnectivityWarning`); the 90 Matterport3D scans are symmetric.

Scan and viewpoint ids become file paths (``{scan}_connectivity.json``, image stores), so only ids
of the form ``[A-Za-z0-9_-]+`` are accepted (:func:`is_safe_id`; every real id is one): a crafted
``../../x`` in ``scans.txt`` or an annotation cannot make the harness read outside the data dir.

All-pairs shortest paths are expensive for the big scans (up to ~350 viewpoints), so they are
computed lazily per scan on first access and cached on the :class:`ScanGraph`.
"""
from __future__ import annotations

import math
import re
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import networkx as nx
import numpy as np

from tagavlm_plugin.errors import read_json_file, read_text_file

CONNECTIVITY_DIRNAME = "connectivity"
"""Sub-folder of a data dir that holds ``{scan}_connectivity.json`` and ``scans.txt``."""
CONNECTIVITY_SUFFIX = "_connectivity.json"
SCANS_FILENAME = "scans.txt"
POSE_LEN = 16
"""A pose is a row-major 4x4 matrix; the translation sits at flat indices 3, 7, 11."""
POSE_TRANSLATION = (3, 7, 11)
SAFE_ID = re.compile(r"[A-Za-z0-9_-]+")
"""Scan, viewpoint and path ids: they are used to build file paths."""
_WARNED_ASYMMETRIC: set[Path] = set()


class AsymmetricConnectivityWarning(UserWarning):
    """A connectivity file's ``unobstructed`` matrix is not symmetric (edges follow DUET: either side)."""


def is_safe_id(value: object) -> bool:
    """True for a string of letters, digits, ``_`` and ``-`` (safe to put in a file name)."""
    return isinstance(value, str) and SAFE_ID.fullmatch(value) is not None


def check_scan_id(scan: object, source: str | Path) -> str:
    """``scan`` when it is a safe id, else ValueError naming ``source`` (where the id came from)."""
    if not is_safe_id(scan):
        raise ValueError(f"{source}: scan id {scan!r} is not of the form [A-Za-z0-9_-]+ "
                         "(ids become file names; path separators and '..' are refused)")
    return scan


@dataclass
class ScanGraph:
    """The navigation graph of one scan plus per-viewpoint positions.

    ``viewpoints`` lists the *included* viewpoints in file order; ``index[vp]`` is the row of
    ``positions`` (float32, (N, 3)) for that viewpoint. ``graph`` is DUET's networkx graph
    (nodes carry ``position`` as float64, like DUET).
    """

    scan: str
    viewpoints: list[str]
    positions: np.ndarray  # (N, 3) float32
    graph: nx.Graph
    file_index: dict[str, int]
    """Position of each viewpoint in the connectivity file (MatterSim's ``ViewPoint.ix``)."""
    index: dict[str, int] = field(init=False)

    def __post_init__(self) -> None:
        self.index = {vp: i for i, vp in enumerate(self.viewpoints)}

    def __contains__(self, viewpoint: object) -> bool:
        return viewpoint in self.index

    def check_viewpoint(self, viewpoint: str, what: str = "viewpoint") -> None:
        """Raise ValueError naming the scan when ``viewpoint`` is not an included viewpoint."""
        if viewpoint not in self.index:
            raise ValueError(f"{what} {viewpoint!r} is not an included viewpoint of scan {self.scan}")

    def position(self, viewpoint: str) -> np.ndarray:
        """float32 (3,) position of ``viewpoint``."""
        self.check_viewpoint(viewpoint)
        return self.positions[self.index[viewpoint]]

    def neighbors(self, viewpoint: str) -> list[str]:
        """Graph neighbours in insertion order (the connectivity file's order)."""
        return list(self.graph.adj[viewpoint])

    def is_edge(self, a: str, b: str) -> bool:
        return self.graph.has_edge(a, b)

    @cached_property
    def _all_pairs(self) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, list[str]]]]:
        distances: dict[str, dict[str, float]] = {}
        paths: dict[str, dict[str, list[str]]] = {}
        for source, (dist, path) in nx.all_pairs_dijkstra(self.graph):
            distances[source] = dist
            paths[source] = path
        return distances, paths

    @property
    def shortest_distances(self) -> dict[str, dict[str, float]]:
        """``d[a][b]`` geodesic metres (DUET's ``shortest_distances[scan]``); computed on first use."""
        return self._all_pairs[0]

    @property
    def shortest_paths(self) -> dict[str, dict[str, list[str]]]:
        """``p[a][b]`` Dijkstra path, both ends included (DUET's ``shortest_paths[scan]``)."""
        return self._all_pairs[1]

    def distance(self, a: str, b: str) -> float:
        """Geodesic distance; ``inf`` when ``b`` is unreachable from ``a`` (disconnected islands)."""
        return self.shortest_distances[a].get(b, math.inf)


def connectivity_dir(data_dir: str | Path) -> Path:
    return Path(data_dir) / CONNECTIVITY_DIRNAME


def read_scan_list(data_dir: str | Path) -> list[str]:
    """Scans named in ``{data_dir}/connectivity/scans.txt`` (raises FileNotFoundError naming it)."""
    path = connectivity_dir(data_dir) / SCANS_FILENAME
    if not path.is_file():
        raise FileNotFoundError(f"scan list not found: {path}")
    scans = [line.strip() for line in read_text_file(path, "scan list").splitlines() if line.strip()]
    for n, scan in enumerate(scans, start=1):
        check_scan_id(scan, f"{path}: line {n}")
    return scans


def read_json_list(path: Path, what: str) -> list:
    """A JSON file whose top level must be a list; errors name the file."""
    items = read_json_file(path, what)
    if not isinstance(items, list):
        raise ValueError(f"{path}: expected a list of {what}, got {type(items).__name__}")
    return items


def check_pose_entry(path: Path, k: int, item: object, keys: tuple[str, ...] = ("image_id", "pose")) -> str:
    """The entry's ``image_id`` once it is an object with a safe id and a pose of 16 finite numbers
    (and every key of ``keys``); else ValueError naming the file, the viewpoint and the field.

    What every reader of a connectivity file needs (the navigation graph, ``render-views``); the
    id becomes a file name, so it goes through :func:`is_safe_id`.
    """
    if not isinstance(item, dict):
        raise ValueError(f"{path}: viewpoint #{k} is a {type(item).__name__}, expected an object")
    for key in keys:
        if key not in item:
            raise ValueError(f"{path}: viewpoint #{k} has no {key!r}")
    if not is_safe_id(item["image_id"]):
        raise ValueError(f"{path}: viewpoint #{k}: 'image_id' must be an id of letters, digits, '_' and '-', "
                         f"got {item['image_id']!r}")
    where = f"{path}: viewpoint {item['image_id']}"
    pose = item["pose"]
    if not isinstance(pose, list):
        raise ValueError(f"{where}: 'pose' must be a list of {POSE_LEN} numbers, got {type(pose).__name__}")
    if len(pose) != POSE_LEN:
        raise ValueError(f"{where} has a pose of {len(pose)} values, expected {POSE_LEN}")
    bad = [v for v in pose if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)]
    if bad:
        raise ValueError(f"{where}: 'pose' must hold {POSE_LEN} finite numbers, got {bad[0]!r}")
    if "included" in item and not isinstance(item["included"], bool):
        raise ValueError(f"{where}: 'included' must be true or false, got {item['included']!r}")
    return item["image_id"]


def check_unique_ids(path: Path, ids: list[str]) -> None:
    """ValueError naming the file and the id when a viewpoint id appears twice (the graph would
    merge two viewpoints into one node, with the second's pose and both rows' edges)."""
    first: dict[str, int] = {}
    for k, vp in enumerate(ids):
        if vp in first:
            raise ValueError(f"{path}: viewpoint #{k}: 'image_id' {vp} repeats viewpoint #{first[vp]} "
                             "(each viewpoint must appear once)")
        first[vp] = k


def _check_viewpoint_entry(path: Path, k: int, item: object, count: int) -> None:
    """ValueError naming the file, the viewpoint and the field when one entry is malformed."""
    check_pose_entry(path, k, item, ("image_id", "pose", "included", "unobstructed"))
    where = f"{path}: viewpoint {item['image_id']}"
    flags = item["unobstructed"]
    if not isinstance(flags, list):
        raise ValueError(f"{where}: 'unobstructed' must be a list of booleans, got {type(flags).__name__}")
    if len(flags) != count:
        raise ValueError(f"{where} has {len(flags)} unobstructed flags for {count} viewpoints")
    if any(not isinstance(f, bool) for f in flags):
        raise ValueError(f"{where}: 'unobstructed' must hold only true/false values")


def _warn_if_asymmetric(path: Path, items: list[dict]) -> None:
    """Warn once per file when ``unobstructed`` differs between (i, j) and (j, i) for included pairs."""
    if path in _WARNED_ASYMMETRIC:
        return
    flags = np.array([item["unobstructed"] for item in items], dtype=bool).reshape(len(items), len(items))
    included = np.array([item["included"] for item in items], dtype=bool)
    both = np.outer(included, included)
    one_sided = int(np.triu((flags != flags.T) & both, k=1).sum())
    if one_sided:
        _WARNED_ASYMMETRIC.add(path)
        warnings.warn(f"{path}: 'unobstructed' is not symmetric for {one_sided} viewpoint pair(s); as DUET's "
                      "load_nav_graphs, an edge is added when either side is unobstructed",
                      AsymmetricConnectivityWarning, stacklevel=3)


def load_scan_graph(data_dir: str | Path, scan: str) -> ScanGraph:
    """Read ``{data_dir}/connectivity/{scan}_connectivity.json`` into a :class:`ScanGraph`."""
    check_scan_id(scan, connectivity_dir(data_dir))
    path = connectivity_dir(data_dir) / f"{scan}{CONNECTIVITY_SUFFIX}"
    if not path.is_file():
        raise FileNotFoundError(f"connectivity file for scan {scan!r} not found: {path}")
    items = read_json_list(path, "viewpoints")
    for k, item in enumerate(items):
        _check_viewpoint_entry(path, k, item, len(items))
    check_unique_ids(path, [item["image_id"] for item in items])
    _warn_if_asymmetric(path, items)

    def translation(item: dict) -> tuple[float, float, float]:
        pose = item["pose"]
        return (pose[POSE_TRANSLATION[0]], pose[POSE_TRANSLATION[1]], pose[POSE_TRANSLATION[2]])

    graph = nx.Graph()
    viewpoints: list[str] = []
    for item in items:
        if not item["included"]:
            continue
        viewpoints.append(item["image_id"])
        graph.add_node(item["image_id"], position=np.array(translation(item)))
    for item in items:
        if not item["included"]:
            continue
        xi = translation(item)
        for j, free in enumerate(item["unobstructed"]):
            other = items[j]
            if free and other["included"]:
                xj = translation(other)
                # float64 from the JSON values, written as DUET does (sum of squares ** 0.5).
                weight = ((xi[0] - xj[0]) ** 2 + (xi[1] - xj[1]) ** 2 + (xi[2] - xj[2]) ** 2) ** 0.5
                graph.add_edge(item["image_id"], other["image_id"], weight=weight)
    positions = np.array([translation(graph_item) for graph_item in items if graph_item["included"]],
                         dtype=np.float32).reshape(-1, 3)  # (N, 3)
    file_index = {item["image_id"]: k for k, item in enumerate(items)}
    return ScanGraph(scan=scan, viewpoints=viewpoints, positions=positions, graph=graph, file_index=file_index)


class _PerScan(Mapping):
    """A read-only ``mapping[scan]`` that loads the scan's table on first access."""

    def __init__(self, connectivity: "Connectivity", attr: str) -> None:
        self._connectivity = connectivity
        self._attr = attr

    def __getitem__(self, scan: str):
        return getattr(self._connectivity.graph(scan), self._attr)

    def __iter__(self) -> Iterator[str]:
        return iter(self._connectivity.scans)

    def __len__(self) -> int:
        return len(self._connectivity.scans)

    def __contains__(self, scan: object) -> bool:
        return scan in self._connectivity.scans


class Connectivity:
    """All navigation graphs of a data dir, each loaded and cached on first use.

    ``shortest_paths[scan][a][b]`` and ``shortest_distances[scan][a][b]`` behave like DUET's
    dict-of-dicts but only compute a scan's all-pairs table when it is first indexed.
    """

    def __init__(self, data_dir: str | Path, scans: list[str] | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.scans: list[str] = list(scans) if scans is not None else read_scan_list(self.data_dir)
        self._scan_set = set(self.scans)
        self._graphs: dict[str, ScanGraph] = {}
        self.shortest_paths: Mapping[str, dict[str, dict[str, list[str]]]] = _PerScan(self, "shortest_paths")
        self.shortest_distances: Mapping[str, dict[str, dict[str, float]]] = _PerScan(self, "shortest_distances")

    def graph(self, scan: str) -> ScanGraph:
        """The :class:`ScanGraph` of ``scan``; an unknown scan raises ValueError naming it."""
        cached = self._graphs.get(scan)
        if cached is not None:
            return cached
        if scan not in self._scan_set:
            if not is_safe_id(scan):
                check_scan_id(scan, connectivity_dir(self.data_dir))
            raise ValueError(
                f"unknown scan {scan!r}: not listed in {connectivity_dir(self.data_dir) / SCANS_FILENAME}"
            )
        graph = self._graphs[scan] = load_scan_graph(self.data_dir, scan)
        return graph

    @property
    def graphs(self) -> Mapping[str, nx.Graph]:
        """DUET-style ``graphs[scan]`` (networkx graphs), loaded lazily."""
        return _PerScan(self, "graph")
