"""Candidates and navigableLocations: a hand-computed golden table and MatterSim/DUET invariants
checked on every included viewpoint of all 90 real scans."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

from harness_adapters.builtin.candidates import (
    CANDIDATE_KEYS,
    NAVIGABLE_HALF_ANGLE_RAD,
    make_candidates,
    navigable_locations,
    sweep_candidates,
    view_elevation,
    view_heading,
    view_toward,
)
from harness_adapters.builtin.connectivity import Connectivity
from tagavlm_plugin.constants import NUM_VIEWS, VIEWS_PER_ROW
from tests.adapters.builtin_world import write_world

DEG = math.pi / 180.0
HORIZON_VIEW_0 = 12  # heading 0, elevation 0
FULL_SWEEP_ENV = "TAGAVLM_FULL_TESTS"
SWEEP_SCANS_DEFAULT = 6

# Hand-computed from the star layout (builtin_world.STAR_POSITIONS), agent at O facing view 12.
# pointId: col = round(heading / 30), row = nearest of -30/0/+30 to the elevation.
# idx: rank in that view's list (|rel_heading| <= 40 deg, by hypot(rel_heading, rel_elevation)).
# order: first appearance when sweeping views 0..35 (row 0 first; within a view by distance).
GOLDEN_STAR = [
    # viewpoint, pointId, idx, heading (deg, relative to view 12, unwrapped), elevation (deg)
    ("A", 12, 1, 0.0, 0.0),                                       # dead ahead
    ("H", 12, 2, math.degrees(math.atan2(0.1, 1.0)), 0.0),        # same view, behind A in the sort
    ("E", 13, 1, math.degrees(math.atan2(0.5, 1.0)), 0.0),        # 26.57 deg -> col 1
    ("G", 24, 1, 0.0, math.degrees(math.atan2(1.0, 3.0))),        # up 18.43 deg -> row 2
    ("B", 15, 1, 90.0, 0.0),                                      # first seen at col 2 (60 deg)
    ("C", 6, 1, 180.0, -45.0),                                    # down 45 deg -> row 0, col 6
    ("D", 23, 1, 315.0, 0.0),                                     # 315 deg -> col 11 (rounds up), not wrapped
]


@pytest.fixture(scope="module")
def star(tmp_path_factory):
    root = write_world(tmp_path_factory.mktemp("world"))
    return Connectivity(root).graph("star")


def test_golden_table_by_hand(star):
    cands = make_candidates(star, "O", HORIZON_VIEW_0)
    assert [c["viewpointId"] for c in cands] == [g[0] for g in GOLDEN_STAR]
    for cand, (vp, point_id, idx, heading_deg, elevation_deg) in zip(cands, GOLDEN_STAR):
        assert tuple(cand) == CANDIDATE_KEYS
        assert (cand["pointId"], cand["idx"]) == (point_id, idx), vp
        assert cand["heading"] == pytest.approx(heading_deg * DEG, abs=1e-6), vp
        assert cand["elevation"] == pytest.approx(elevation_deg * DEG, abs=1e-6), vp
        assert cand["scanId"] == "star"


def test_golden_relative_to_another_view(star):
    # Facing view 27 (heading 90 deg, elevation +30 deg): headings shift by -90 deg, elevations by -30 deg.
    by_vp = {c["viewpointId"]: c for c in make_candidates(star, "O", 27)}
    assert by_vp["B"]["heading"] == pytest.approx(0.0, abs=1e-6)
    assert by_vp["D"]["heading"] == pytest.approx(225.0 * DEG, abs=1e-6)
    assert by_vp["C"]["elevation"] == pytest.approx(-75.0 * DEG, abs=1e-6)
    assert by_vp["B"]["pointId"] == 15 and by_vp["B"]["idx"] == 1  # view-independent


def test_excluded_viewpoint_is_never_a_candidate(star):
    assert "X" not in star
    assert "X" not in {c["viewpointId"] for c in make_candidates(star, "O", HORIZON_VIEW_0)}


def test_navigable_locations_window_and_sort(star):
    locs = navigable_locations(star, "O", 0.0, 0.0)
    assert locs[0].viewpointId == "O" and locs[0].rel_distance == 0.0
    # D sits at -45 deg, outside the 40 deg window; B at 90 deg; C behind.
    assert [loc.viewpointId for loc in locs[1:]] == ["A", "H", "G", "E"]
    assert locs[3].rel_elevation == pytest.approx(math.atan2(1.0, 3.0))
    assert NAVIGABLE_HALF_ANGLE_RAD == pytest.approx(40 * DEG)


def test_view_toward_and_bad_view_index(star):
    assert view_toward(star, "O", "C") == 6
    with pytest.raises(ValueError, match="not a graph neighbour"):
        view_toward(star, "A", "C")
    with pytest.raises(ValueError, match="viewIndex"):
        make_candidates(star, "O", NUM_VIEWS)
    with pytest.raises(ValueError, match="not an included viewpoint"):
        make_candidates(star, "X", 0)


def _check_invariants(graph, vp: str, view_index: int) -> None:
    """MatterSim/DUET invariants of one candidate list, derived from positions alone."""
    cands = make_candidates(graph, vp, view_index)
    ids = [c["viewpointId"] for c in cands]
    assert len(ids) == len(set(ids)), (graph.scan, vp, "a neighbour listed twice")
    assert set(ids) == set(graph.neighbors(vp)), (graph.scan, vp, "candidate set != graph neighbours")
    if not cands:
        return
    here = graph.positions[graph.index[vp]].astype(np.float64)
    pts = np.array([graph.positions[graph.index[v]] for v in ids], dtype=np.float32)
    off = (pts - graph.positions[graph.index[vp]]).astype(np.float64)  # (K, 3)
    H = np.arctan2(off[:, 0], off[:, 1])  # (K,)
    E = np.arctan2(off[:, 2], np.hypot(off[:, 0], off[:, 1]))  # (K,)
    views = np.arange(NUM_VIEWS)
    vh = (views % VIEWS_PER_ROW) * (30 * DEG)  # (36,)
    ve = (views // VIEWS_PER_ROW - 1) * (30 * DEG)  # (36,)
    rel_h = np.angle(np.exp(1j * (H[:, None] - vh[None, :])))  # (K, 36) wrapped
    rel_e = E[:, None] - ve[None, :]  # (K, 36)
    window = np.abs(rel_h) <= NAVIGABLE_HALF_ANGLE_RAD + 1e-9  # (K, 36)
    dist = np.where(window, np.hypot(rel_h, rel_e), np.inf)  # (K, 36)
    point_ids = np.array([c["pointId"] for c in cands])
    # pointId is the view where the neighbour is nearest the view centre.
    best = dist[np.arange(len(cands)), point_ids]
    assert np.all(best <= dist.min(axis=1) + 1e-9), (graph.scan, vp, "pointId is not the nearest view")
    # idx is the neighbour's position in that view's sorted navigable list (self = 0).
    for k, c in enumerate(cands):
        col = dist[:, c["pointId"]]
        assert c["idx"] == 1 + int(np.sum(col < col[k])), (graph.scan, vp, c["viewpointId"], "idx")
    # Order = first appearance sweeping views 0..35: first navigable view index never decreases.
    first_view = np.argmax(window, axis=1)
    assert np.all(np.diff(first_view) >= 0), (graph.scan, vp, "order")
    # Headings/elevations relative to the current view agree with the positions.
    rel = np.array([c["heading"] for c in cands]) + view_heading(view_index)
    assert np.allclose(np.angle(np.exp(1j * (rel - H))), 0.0, atol=1e-6), (graph.scan, vp, "heading")
    elev = np.array([c["elevation"] for c in cands]) + view_elevation(view_index)
    assert np.allclose(elev, E, atol=1e-6), (graph.scan, vp, "elevation")
    assert np.allclose([c["position"] for c in cands], pts, atol=0), (graph.scan, vp, "position")
    assert here.shape == (3,)


def test_invariants_on_every_viewpoint_of_all_scans(data_dir):
    conn = Connectivity(data_dir)
    assert len(conn.scans) == 90
    n = 0
    for s, scan in enumerate(conn.scans):
        graph = conn.graph(scan)
        for v, vp in enumerate(graph.viewpoints):
            _check_invariants(graph, vp, (s + v) % NUM_VIEWS)
            n += 1
    assert n == 10567


def test_closed_form_equals_literal_duet_sweep(data_dir):
    """The closed form equals DUET's 36-view sweep over navigableLocations (all scans with TAGAVLM_FULL_TESTS=1)."""
    conn = Connectivity(data_dir)
    scans = conn.scans if os.environ.get(FULL_SWEEP_ENV) else conn.scans[:SWEEP_SCANS_DEFAULT]
    for scan in scans:
        graph = conn.graph(scan)
        for v, vp in enumerate(graph.viewpoints):
            view_index = v % NUM_VIEWS
            fast = make_candidates(graph, vp, view_index)
            slow = sweep_candidates(graph, vp, view_index)
            assert [(c["viewpointId"], c["pointId"], c["idx"]) for c in fast] == \
                   [(c["viewpointId"], c["pointId"], c["idx"]) for c in slow], (scan, vp)
            assert [c["heading"] for c in fast] == pytest.approx([c["heading"] for c in slow], abs=1e-12)
            assert [c["elevation"] for c in fast] == pytest.approx([c["elevation"] for c in slow], abs=1e-12)
