"""Metric formulas on hand-made paths (DUET and the official R2R variant), values worked out by hand."""
from __future__ import annotations

import math

import pytest

from harness_adapters.builtin.metrics import (
    DUET_KEYS,
    OFFICIAL_KEYS,
    aggregate,
    aggregate_official,
    cls_score,
    episode_metrics,
    ndtw,
    official_episode_metrics,
)

# Five viewpoints on a line, 2 m apart: geodesic distance = |x_i - x_j|.
X = {"A": 0.0, "B": 2.0, "C": 4.0, "D": 6.0, "E": 8.0}
DIST = {a: {b: abs(X[a] - X[b]) for b in X} for a in X}
EDGES = {("A", "B"), ("B", "C"), ("C", "D"), ("D", "E")}


def is_edge(a: str, b: str) -> bool:
    return (a, b) in EDGES or (b, a) in EDGES


def test_duet_episode_metrics_by_hand():
    m = episode_metrics(DIST, [["A"], ["B"], ["C", "D"]], ["A", "B", "C"])
    assert m["nav_error"] == 2.0  # d(D, C)
    assert m["oracle_error"] == 0.0  # passed C
    assert m["trajectory_lengths"] == 6.0
    assert m["action_steps"] == 2 and m["trajectory_steps"] == 3
    assert m["success"] == 1.0 and m["oracle_success"] == 1.0
    assert m["spl"] == pytest.approx(4.0 / 6.0)
    # DTW(A B C D, A B C): the extra D is matched to C at cost 2.
    assert m["nDTW"] == pytest.approx(math.exp(-2.0 / (3 * 3.0)))
    assert m["SDTW"] == m["nDTW"]
    # Coverage: every reference node is on the path -> PC = 1; EPL = 4, TL = 6 -> LS = 4 / (4 + 2).
    assert m["CLS"] == pytest.approx(4.0 / 6.0)


def test_dtw_table_by_hand():
    # pred A B D vs ref A B C: DTW = 2 (worked out cell by cell), CLS with PC = (1 + 1 + e^(-2/3)) / 3.
    assert ndtw(DIST, ["A", "B", "D"], ["A", "B", "C"]) == pytest.approx(math.exp(-2.0 / 9.0))
    pc = (2.0 + math.exp(-2.0 / 3.0)) / 3.0
    epl = pc * 4.0
    assert cls_score(DIST, ["A", "B", "D"], ["A", "B", "C"]) == pytest.approx(pc * epl / (epl + abs(epl - 6.0)))


def test_success_radius_is_strict():
    m = episode_metrics(DIST, [["A"], ["B"]], ["A", "B", "C"])  # NE = d(B, C) = 2 < 3
    assert m["success"] == 1.0
    far = {a: {b: 1.5 * abs(X[a] - X[b]) for b in X} for a in X}  # edges 3 m long
    m = episode_metrics(far, [["A"], ["B"]], ["A", "B", "C"])
    assert m["nav_error"] == 3.0 and m["success"] == 0.0 and m["spl"] == 0.0 and m["SDTW"] == 0.0


def test_stop_at_start_and_floor():
    m = episode_metrics(DIST, [["A"]], ["A", "B", "C"])
    assert m["trajectory_lengths"] == 0.0 and m["nav_error"] == 4.0 and m["success"] == 0.0
    # Zero-length ground truth: DUET's 0.01 floor turns 0/0 into SPL 0; CLS counts it a perfect match.
    m = episode_metrics(DIST, [["A"]], ["A"])
    assert m["success"] == 1.0 and m["spl"] == 0.0 and m["CLS"] == 1.0 and m["nDTW"] == 1.0


def test_official_spl_uses_start_goal_distance():
    # Ground truth B A B C is not shortest: L_G = 6 but d(B, C) = 2.
    traj = [["B"], ["C"], ["D"], ["C"]]
    duet = episode_metrics(DIST, traj, ["B", "A", "B", "C"])
    assert duet["spl"] == pytest.approx(6.0 / 6.0)
    triples = [[vp, 0.0, 0.0] for step in traj for vp in step]
    off = official_episode_metrics(DIST, is_edge, triples, ["B", "A", "B", "C"])
    assert off["spl"] == pytest.approx(2.0 / 6.0)
    assert off["shortest_path_lengths"] == 2.0 and off["trajectory_lengths"] == 6.0


def test_official_ignores_turns_and_checks_edges():
    triples = [["A", 0.0, 0.0], ["A", 0.5, 0.0], ["B", 0.5, 0.0]]
    off = official_episode_metrics(DIST, is_edge, triples, ["A", "B"])
    assert off["trajectory_lengths"] == 2.0 and off["trajectory_steps"] == 2
    with pytest.raises(ValueError, match="from A to C"):
        official_episode_metrics(DIST, is_edge, [["A", 0, 0], ["C", 0, 0]], ["A", "C"])
    with pytest.raises(ValueError, match="not at the episode start"):
        official_episode_metrics(DIST, is_edge, [["B", 0, 0]], ["A", "C"])


def test_trajectory_must_start_at_start():
    with pytest.raises(ValueError, match="not at the episode start"):
        episode_metrics(DIST, [["B"]], ["A", "B"])
    with pytest.raises(ValueError, match="empty"):
        episode_metrics(DIST, [], ["A", "B"])


def test_aggregate_duet_keys_and_percentages():
    good = episode_metrics(DIST, [["A"], ["B"], ["C"]], ["A", "B", "C"])
    bad = episode_metrics(DIST, [["A"]], ["A", "B", "C"])
    agg = aggregate([good, bad])
    assert tuple(agg) == DUET_KEYS
    assert agg["sr"] == 50.0 and agg["oracle_sr"] == 50.0 and agg["spl"] == 50.0
    assert agg["lengths"] == 2.0 and agg["nav_error"] == 2.0 and agg["steps"] == 1.0
    assert good["nDTW"] == 1.0
    assert agg["nDTW"] == pytest.approx(50.0 * (1.0 + bad["nDTW"]))
    off = aggregate_official([
        official_episode_metrics(DIST, is_edge, [["A", 0, 0], ["B", 0, 0], ["C", 0, 0]], ["A", "B", "C"]),
        official_episode_metrics(DIST, is_edge, [["A", 0, 0]], ["A", "B", "C"]),
    ])
    assert tuple(off) == OFFICIAL_KEYS
    assert off["success_rate"] == 0.5 and off["spl"] == 0.5  # fractions, not percentages
    with pytest.raises(ValueError):
        aggregate([])
