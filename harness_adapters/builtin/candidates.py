"""MatterSim's ``navigableLocations`` and DUET's candidate list, without MatterSim.

Conventions (``../shared/docs/DESIGN.md`` §3): heading is measured from world +y clockwise toward
+x (``atan2(dx, dy)``), elevation is ``atan2(dz, |d_xy|)``, radians. A neighbour is navigable from a
camera heading ``h`` when the horizontal angle between them is at most half the horizontal field
of view (``vfov * W / H / 2`` = 40 degrees for DUET's 60 degree, 640x480 camera); there is no
vertical test. ``navigableLocations[0]`` is the current viewpoint; the others are sorted by
``hypot(rel_heading, rel_elevation)``.

DUET builds its candidate list by sweeping the 36 discrete views and keeping, for each
neighbour, the view where it is closest to the view centre. That sweep has a closed form
(:func:`make_candidates`): ``pointId = 12 * row + col`` with ``col`` the nearest 30 degree heading
and ``row`` the nearest elevation row, ``idx`` its rank in that view's navigable list, list order =
first appearance in the sweep. :func:`sweep_candidates` is the literal sweep, kept as the
reference the closed form is tested against.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tagavlm_plugin.constants import HORIZON_ROW, NUM_VIEWS, VIEW_STEP_RAD, VIEWS_PER_ROW
from tagavlm_plugin.geometry import view_elevation, view_heading

from .connectivity import ScanGraph

CAMERA_VFOV_RAD = math.radians(60.0)
"""DUET's camera vertical field of view (``VFOV = 60``)."""
CAMERA_WIDTH = 640
CAMERA_HEIGHT = 480
NAVIGABLE_HALF_ANGLE_RAD = CAMERA_VFOV_RAD * CAMERA_WIDTH / CAMERA_HEIGHT / 2
"""MatterSim's navigability window: |rel_heading| <= vfov * W / H / 2 (40 degrees)."""
NUM_ROWS = NUM_VIEWS // VIEWS_PER_ROW
TWO_PI = 2.0 * math.pi

CANDIDATE_KEYS = ("viewpointId", "pointId", "idx", "heading", "elevation", "scanId", "position")
"""Keys of a candidate dict (DUET's minus ``feature``, MapGPT's minus ``image``)."""


@dataclass(frozen=True)
class Location:
    """One entry of MatterSim's ``navigableLocations`` (``MatterSim.ViewPoint``)."""

    viewpointId: str
    ix: int
    x: float
    y: float
    z: float
    rel_heading: float
    rel_elevation: float
    rel_distance: float

    @property
    def point(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z)


@dataclass(frozen=True)
class _Neighbourhood:
    """Geometry of a viewpoint's graph neighbours, computed once per (scan, viewpoint)."""

    ids: tuple[str, ...]
    file_ix: tuple[int, ...]
    points: np.ndarray  # (K, 3) float32 target positions
    abs_heading: np.ndarray  # (K,) float64 atan2(dx, dy) in (-pi, pi]
    abs_elevation: np.ndarray  # (K,) float64 atan2(dz, |d_xy|)
    distance: np.ndarray  # (K,) float64 |d|
    self_location_xyz: tuple[float, float, float]


def _neighbourhood(scan_graph: ScanGraph, viewpoint: str) -> _Neighbourhood:
    cache = scan_graph.__dict__.setdefault("_neighbourhood_cache", {})
    hood = cache.get(viewpoint)
    if hood is not None:
        return hood
    scan_graph.check_viewpoint(viewpoint)
    ids = tuple(scan_graph.neighbors(viewpoint))
    here = scan_graph.positions[scan_graph.index[viewpoint]]  # (3,) float32
    points = scan_graph.positions[[scan_graph.index[v] for v in ids]].reshape(-1, 3)  # (K, 3) float32
    offset = (points - here).astype(np.float64)  # (K, 3), differences taken in float32 like MatterSim
    horizontal = np.hypot(offset[:, 0], offset[:, 1])  # (K,)
    hood = _Neighbourhood(
        ids=ids,
        file_ix=tuple(scan_graph.file_index[v] for v in ids),
        points=points,
        abs_heading=np.arctan2(offset[:, 0], offset[:, 1]),
        abs_elevation=np.arctan2(offset[:, 2], horizontal),
        distance=np.sqrt((offset ** 2).sum(axis=1)),
        self_location_xyz=tuple(float(c) for c in here),
    )
    cache[viewpoint] = hood
    return hood


def _wrap_array(angles: np.ndarray) -> np.ndarray:
    """Wrap to (-pi, pi], as MatterSim normalises ``rel_heading``."""
    wrapped = np.mod(angles + math.pi, TWO_PI) - math.pi  # [-pi, pi)
    return np.where(wrapped <= -math.pi, wrapped + TWO_PI, wrapped)


def navigable_locations(scan_graph: ScanGraph, viewpoint: str, heading: float, elevation: float) -> list[Location]:
    """MatterSim's ``state.navigableLocations`` at a camera pose: self first, then sorted neighbours."""
    hood = _neighbourhood(scan_graph, viewpoint)
    x, y, z = hood.self_location_xyz
    here = Location(viewpoint, scan_graph.file_index[viewpoint], x, y, z, 0.0, 0.0, 0.0)
    if not hood.ids:
        return [here]
    rel_heading = _wrap_array(hood.abs_heading - heading)  # (K,)
    rel_elevation = hood.abs_elevation - elevation  # (K,)
    visible = np.flatnonzero(np.abs(rel_heading) <= NAVIGABLE_HALF_ANGLE_RAD)
    order = visible[np.argsort(np.hypot(rel_heading[visible], rel_elevation[visible]), kind="stable")]
    out = [here]
    for k in order.tolist():
        px, py, pz = (float(c) for c in hood.points[k])
        out.append(Location(hood.ids[k], hood.file_ix[k], px, py, pz,
                            float(rel_heading[k]), float(rel_elevation[k]), float(hood.distance[k])))
    return out


def navigable_locations_at_view(scan_graph: ScanGraph, viewpoint: str, view_index: int) -> list[Location]:
    """:func:`navigable_locations` at discrete view ``view_index``, cached (the simulator's hot path)."""
    _check_view_index(view_index)
    cache = scan_graph.__dict__.setdefault("_navigable_cache", {})
    key = (viewpoint, view_index)
    locations = cache.get(key)
    if locations is None:
        locations = cache[key] = tuple(
            navigable_locations(scan_graph, viewpoint, view_heading(view_index), view_elevation(view_index)))
    return list(locations)


@dataclass(frozen=True)
class _CandidateBase:
    """The view-independent part of a candidate: which view sees it best, at which rank."""

    viewpoint: str
    point_id: int
    idx: int
    rel_heading: float  # relative to the heading of view point_id
    abs_elevation: float
    position: tuple[float, float, float]


def _candidate_bases(scan_graph: ScanGraph, viewpoint: str) -> tuple[_CandidateBase, ...]:
    cache = scan_graph.__dict__.setdefault("_candidate_cache", {})
    bases = cache.get(viewpoint)
    if bases is not None:
        return bases
    hood = _neighbourhood(scan_graph, viewpoint)
    heading_mod = np.mod(hood.abs_heading, TWO_PI)  # (K,) in [0, 2pi)
    cols = np.mod(np.floor(heading_mod / VIEW_STEP_RAD + 0.5), VIEWS_PER_ROW).astype(np.int64)  # (K,)
    row_elev = (np.arange(NUM_ROWS) - HORIZON_ROW) * VIEW_STEP_RAD  # (R,)
    rows = np.argmin(np.abs(hood.abs_elevation[:, None] - row_elev[None, :]), axis=1)  # (K,)
    point_ids = rows * VIEWS_PER_ROW + cols  # (K,)
    # First appearance in the 0..35 sweep: row 0 comes first and navigability ignores elevation,
    # so it is the first column whose window contains the neighbour, ranked within that view.
    col_heads = np.arange(VIEWS_PER_ROW) * VIEW_STEP_RAD  # (C,)
    rel_all = _wrap_array(hood.abs_heading[:, None] - col_heads[None, :])  # (K, C)
    in_window = np.abs(rel_all) <= NAVIGABLE_HALF_ANGLE_RAD  # (K, C)
    first_col = np.argmax(in_window, axis=1)  # (K,)
    first_dist = np.hypot(rel_all[np.arange(len(first_col)), first_col],
                          hood.abs_elevation - row_elev[0])  # (K,)
    order = np.lexsort((first_dist, first_col))
    bases = []
    for k in order.tolist():
        col = int(cols[k])
        row = int(rows[k])
        rel_h = rel_all[:, col]  # (K,) relative headings at the best view
        rel_e = hood.abs_elevation - row_elev[row]  # (K,)
        window = np.abs(rel_h) <= NAVIGABLE_HALF_ANGLE_RAD
        dist = np.hypot(rel_h, rel_e)
        rank = int(np.count_nonzero(window & (dist < dist[k])))
        bases.append(_CandidateBase(
            viewpoint=hood.ids[k], point_id=int(point_ids[k]), idx=rank + 1,
            rel_heading=float(rel_h[k]), abs_elevation=float(hood.abs_elevation[k]),
            position=tuple(float(c) for c in hood.points[k]),
        ))
    bases = cache[viewpoint] = tuple(bases)
    return bases


def view_toward(scan_graph: ScanGraph, viewpoint: str, neighbour: str) -> int:
    """The discrete view (``pointId``) in which ``neighbour`` is best seen from ``viewpoint``.

    DUET teleports the agent with this view's heading/elevation after a hop, so the agent
    arrives facing the way it moved. A non-neighbour raises ValueError naming both viewpoints.
    """
    for b in _candidate_bases(scan_graph, viewpoint):
        if b.viewpoint == neighbour:
            return b.point_id
    raise ValueError(f"{neighbour!r} is not a graph neighbour of {viewpoint!r} in scan {scan_graph.scan}")


def _check_view_index(view_index: int) -> None:
    if not 0 <= view_index < NUM_VIEWS:
        raise ValueError(f"viewIndex must be in [0, {NUM_VIEWS}), got {view_index}")


def make_candidates(scan_graph: ScanGraph, viewpoint: str, view_index: int) -> list[dict]:
    """DUET's ``make_candidate`` for an agent at ``viewpoint`` looking along view ``view_index``.

    ``heading``/``elevation`` are relative to that view and not wrapped (DUET adds the view's
    heading offset to MatterSim's wrapped ``rel_heading``).
    """
    _check_view_index(view_index)
    base_heading = view_heading(view_index)
    base_elevation = view_elevation(view_index)
    out = []
    for b in _candidate_bases(scan_graph, viewpoint):
        out.append({
            "viewpointId": b.viewpoint,
            "pointId": b.point_id,
            "idx": b.idx,
            "heading": (view_heading(b.point_id) - base_heading) + b.rel_heading,
            "elevation": (view_elevation(b.point_id) - base_elevation) + (b.abs_elevation - view_elevation(b.point_id)),
            "scanId": scan_graph.scan,
            "position": b.position,
        })
    return out


def sweep_candidates(scan_graph: ScanGraph, viewpoint: str, view_index: int) -> list[dict]:
    """Reference: DUET's literal 36-view sweep over :func:`navigable_locations` (slow; for tests)."""
    _check_view_index(view_index)
    base_heading = view_heading(view_index)
    base_elevation = view_elevation(view_index)
    best: dict[str, dict] = {}
    for ix in range(NUM_VIEWS):
        cam_heading, cam_elevation = view_heading(ix), view_elevation(ix)
        for j, loc in enumerate(navigable_locations(scan_graph, viewpoint, cam_heading, cam_elevation)[1:]):
            distance = math.hypot(loc.rel_heading, loc.rel_elevation)
            if loc.viewpointId not in best or distance < best[loc.viewpointId]["_distance"]:
                best[loc.viewpointId] = {
                    "viewpointId": loc.viewpointId,
                    "pointId": ix,
                    "idx": j + 1,
                    "heading": (cam_heading - base_heading) + loc.rel_heading,
                    "elevation": (cam_elevation - base_elevation) + loc.rel_elevation,
                    "scanId": scan_graph.scan,
                    "position": loc.point,
                    "_distance": distance,
                }
    for cand in best.values():
        del cand["_distance"]
    return list(best.values())
