"""R2R metrics: DUET's ``_eval_item`` / ``eval_metrics`` and the official R2R evaluation variant.

With ``d`` the geodesic distance, ``P`` the flattened predicted path and ``G`` the ground truth:
``NE = d(P[-1], G[-1])``, ``OE = min_p d(p, G[-1])``, ``TL = sum d(P_k, P_k+1)``, ``SR = 1[NE < 3]``,
``OSR = 1[OE < 3]``, ``SPL = SR * L_G / max(TL, L_G, 0.01)``, ``nDTW = exp(-DTW / (3 |G|))``,
``SDTW = SR * nDTW``, ``CLS = PC * LS``. DUET reports rates x100 under its own key names.

The official evaluation (Anderson et al.'s ``eval.py``) takes ``[viewpoint, heading, elevation]``
triples, requires every change of viewpoint to be a graph edge, uses ``d(start, goal)`` as the
SPL reference without the 0.01 floor, and reports fractions.

Distances are passed as DUET's per-scan mapping ``distances[a][b]`` so that these functions run
on ``env.shortest_distances[scan]`` from any harness.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from tagavlm_plugin.constants import SUCCESS_RADIUS_M

Distances = Mapping[str, Mapping[str, float]]
SPL_LENGTH_FLOOR_M = 0.01
"""DUET's floor on the SPL denominator (avoids 0/0 for a zero-length ground truth)."""
PERCENT = 100.0

DUET_KEYS = ("action_steps", "steps", "lengths", "nav_error", "oracle_error", "sr", "oracle_sr", "spl",
             "nDTW", "SDTW", "CLS")
"""Aggregate keys of DUET's ``eval_metrics`` in its order; the last six are percentages."""
EPISODE_METRIC_KEYS = ("nav_error", "oracle_error", "action_steps", "trajectory_steps", "trajectory_lengths",
                       "success", "spl", "oracle_success", "nDTW", "SDTW", "CLS")
"""Keys of :func:`episode_metrics` (one episode's scores), which :func:`aggregate` averages."""
OFFICIAL_KEYS = ("length", "nav_error", "oracle_error", "steps", "success_rate", "oracle_rate", "spl")


def _goal_row(distances: Distances, goal: str, viewpoints: Sequence[str]) -> Mapping[str, float]:
    """``distances[goal]``, checked to reach every viewpoint of ``viewpoints`` and ``goal`` itself.

    A goal on another island of the graph (or a viewpoint with no neighbours) has no geodesic
    distance; raise ValueError naming both rather than a bare KeyError.
    """
    try:
        row = distances[goal]
    except KeyError:
        raise ValueError(f"goal viewpoint {goal!r} is not a viewpoint of the navigation graph") from None
    for vp in viewpoints:
        if vp not in row:
            raise ValueError(f"viewpoint {vp!r} is not reachable from the goal {goal!r} on the navigation graph "
                             "(no geodesic distance: check the connectivity or the ground-truth path)")
    return row


def _path_length(distances: Distances, nodes: Sequence[str]) -> float:
    return float(sum(distances[a][b] for a, b in zip(nodes[:-1], nodes[1:])))


def ndtw(distances: Distances, prediction: Sequence[str], reference: Sequence[str],
         threshold: float = SUCCESS_RADIUS_M) -> float:
    """Normalised dynamic time warping (Ilharco et al. 2019) between two viewpoint sequences."""
    n, m = len(prediction), len(reference)
    dtw = np.full((n + 1, m + 1), np.inf)
    dtw[0, 0] = 0.0
    for i in range(1, n + 1):
        row = distances[prediction[i - 1]]
        for j in range(1, m + 1):
            best_prev = min(dtw[i - 1, j], dtw[i, j - 1], dtw[i - 1, j - 1])
            dtw[i, j] = row[reference[j - 1]] + best_prev
    return float(math.exp(-dtw[n, m] / (m * threshold)))


def cls_score(distances: Distances, prediction: Sequence[str], reference: Sequence[str],
              threshold: float = SUCCESS_RADIUS_M) -> float:
    """Coverage weighted by length score (Jain et al. 2019), as DUET's ``cal_cls``."""
    coverage = float(np.mean([math.exp(-min(distances[u][v] for v in prediction) / threshold) for u in reference]))
    expected = coverage * _path_length(distances, reference)
    actual = _path_length(distances, prediction)
    denom = expected + abs(expected - actual)
    # Both lengths zero (a one-node reference and a path that never moved) is a perfect match.
    score = expected / denom if denom > 0 else 1.0
    return coverage * score


def episode_metrics(distances: Distances, trajectory: Sequence[Sequence[str]], gt_path: Sequence[str],
                    radius: float = SUCCESS_RADIUS_M) -> dict[str, float]:
    """DUET's per-episode scores. ``trajectory`` is DUET's nested path ``[[start], [vps...], ...]``.

    Keys: ``nav_error, oracle_error, action_steps, trajectory_steps, trajectory_lengths, success,
    spl, oracle_success, nDTW, SDTW, CLS`` (rates as 0/1 and fractions, like DUET).
    """
    path = [vp for step in trajectory for vp in step]
    if not path:
        raise ValueError("trajectory is empty: it must start with [start_viewpoint]")
    if path[0] != gt_path[0]:
        raise ValueError(f"trajectory starts at {path[0]!r}, not at the episode start {gt_path[0]!r}")
    goal = gt_path[-1]
    goal_row = _goal_row(distances, goal, [*path, *gt_path])
    nav_error = float(goal_row[path[-1]])
    oracle_error = float(min(goal_row[vp] for vp in path))
    length = _path_length(distances, path)
    gt_length = _path_length(distances, gt_path)
    success = float(nav_error < radius)
    dtw = ndtw(distances, path, gt_path, radius)
    return {
        "nav_error": nav_error,
        "oracle_error": oracle_error,
        "action_steps": len(trajectory) - 1,
        "trajectory_steps": len(path) - 1,
        "trajectory_lengths": length,
        "success": success,
        "spl": success * gt_length / max(length, gt_length, SPL_LENGTH_FLOOR_M),
        "oracle_success": float(oracle_error < radius),
        "nDTW": dtw,
        "SDTW": success * dtw,
        "CLS": cls_score(distances, path, gt_path, radius),
    }


def means(per_episode: Sequence[Mapping[str, float]]):
    """``mean(key)`` over the episodes (refuses an empty list: a mean of nothing is no result)."""
    if not per_episode:
        raise ValueError("no episodes to aggregate")
    return lambda key: float(np.mean([m[key] for m in per_episode]))


def aggregate(per_episode: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """DUET's averaged ``eval_metrics`` dict (``sr``, ``spl``, ... x100) over per-episode scores."""
    mean = means(per_episode)
    return {
        "action_steps": mean("action_steps"),
        "steps": mean("trajectory_steps"),
        "lengths": mean("trajectory_lengths"),
        "nav_error": mean("nav_error"),
        "oracle_error": mean("oracle_error"),
        "sr": mean("success") * PERCENT,
        "oracle_sr": mean("oracle_success") * PERCENT,
        "spl": mean("spl") * PERCENT,
        "nDTW": mean("nDTW") * PERCENT,
        "SDTW": mean("SDTW") * PERCENT,
        "CLS": mean("CLS") * PERCENT,
    }


def official_episode_metrics(distances: Distances, is_edge, triples: Sequence[Sequence], gt_path: Sequence[str],
                             radius: float = SUCCESS_RADIUS_M) -> dict[str, float]:
    """The official R2R ``_score_item`` on a flattened ``[[vp, heading, elevation], ...]`` trajectory.

    ``is_edge(a, b)`` tells whether the navigation graph has the edge; a move along a non-edge
    raises ValueError naming both viewpoints (the official script refuses such trajectories).
    """
    if not triples:
        raise ValueError("trajectory is empty")
    start, goal = gt_path[0], gt_path[-1]
    if triples[0][0] != start:
        raise ValueError(f"trajectory starts at {triples[0][0]!r}, not at the episode start {start!r}")
    viewpoints = [t[0] for t in triples]
    goal_row = _goal_row(distances, goal, [*viewpoints, start])
    length = 0.0
    for prev, curr in zip(viewpoints[:-1], viewpoints[1:]):
        if prev != curr:
            if not is_edge(prev, curr):
                raise ValueError(f"trajectory moves from {prev} to {curr} but the navigation graph has no such edge")
            length += distances[prev][curr]
    nav_error = float(goal_row[viewpoints[-1]])
    oracle_error = float(min(goal_row[vp] for vp in viewpoints))
    shortest = float(distances[start][goal])
    success = float(nav_error < radius)
    denom = max(length, shortest)
    return {
        "nav_error": nav_error,
        "oracle_error": oracle_error,
        "trajectory_steps": len(triples) - 1,
        "trajectory_lengths": length,
        "shortest_path_lengths": shortest,
        "success": success,
        "oracle_success": float(oracle_error < radius),
        # The official script divides without a floor; a zero-length start==goal episode that
        # stops at once is a success with SPL 1 (0/0 is taken as a perfect ratio).
        "spl": success * (shortest / denom if denom > 0 else 1.0),
    }


def aggregate_official(per_episode: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """The official script's summary (fractions, its key names)."""
    mean = means(per_episode)
    return {
        "length": mean("trajectory_lengths"),
        "nav_error": mean("nav_error"),
        "oracle_error": mean("oracle_error"),
        "steps": mean("trajectory_steps"),
        "success_rate": mean("success"),
        "oracle_rate": mean("oracle_success"),
        "spl": mean("spl"),
    }
