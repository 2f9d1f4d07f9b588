"""R4R's path-fidelity metrics equal DUET's ``r2r/env.py`` (``--dataset r4r``) on R4R trajectories.

DUET scores R4R with the R2R env's ``_eval_item``: NE/OE against the last reference viewpoint, SPL
with the 0.01 floor, ``cal_dtw`` (nDTW, SDTW) and ``cal_cls`` at a 3 m threshold — the same
formulas as google-research ``r4r/dtw.py`` and ``r4r/cls.py``. The replica below restates them
formula by formula (numpy, as DUET computes them); ours must agree on every key, on the shortest
agent, on the reference itself and on random walks with multi-hop decisions.
"""
from __future__ import annotations

import random

import numpy as np
import pytest

from harness_adapters.builtin import metrics
from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.datasets.r4r import make_r4r

MARGIN = 3.0


def _duet_dtw(d, prediction, reference, success):
    table = np.inf * np.ones((len(prediction) + 1, len(reference) + 1))
    table[0][0] = 0
    for i in range(1, len(prediction) + 1):
        for j in range(1, len(reference) + 1):
            table[i][j] = d[prediction[i - 1]][reference[j - 1]] + min(table[i - 1][j], table[i][j - 1],
                                                                      table[i - 1][j - 1])
    ndtw = np.exp(-table[len(prediction)][len(reference)] / (MARGIN * len(reference)))
    return {"nDTW": ndtw, "SDTW": success * ndtw}


def _duet_cls(d, prediction, reference):
    def length(nodes):
        return np.sum([d[a][b] for a, b in zip(nodes[:-1], nodes[1:])])

    coverage = np.mean([np.exp(-np.min([d[u][v] for v in prediction]) / MARGIN) for u in reference])
    expected = coverage * length(reference)
    return coverage * expected / (expected + np.abs(expected - length(prediction)))


def _duet_eval_item(d, pred_path, gt_path):
    path = sum(pred_path, [])
    nearest = min(path, key=lambda vp: d[vp][gt_path[-1]])
    scores = {"nav_error": d[path[-1]][gt_path[-1]], "oracle_error": d[nearest][gt_path[-1]],
              "action_steps": len(pred_path) - 1, "trajectory_steps": len(path) - 1,
              "trajectory_lengths": np.sum([d[a][b] for a, b in zip(path[:-1], path[1:])])}
    gt_lengths = np.sum([d[a][b] for a, b in zip(gt_path[:-1], gt_path[1:])])
    scores["success"] = float(scores["nav_error"] < MARGIN)
    scores["spl"] = scores["success"] * gt_lengths / max(scores["trajectory_lengths"], gt_lengths, 0.01)
    scores["oracle_success"] = float(scores["oracle_error"] < MARGIN)
    scores.update(_duet_dtw(d, path, gt_path, scores["success"]))
    scores["CLS"] = _duet_cls(d, path, gt_path)
    return scores


def _trajectories(item, graph, rng):
    """The shortest agent, the reference walked hop by hop, and two random multi-hop walks."""
    start, goal = item["path"][0], item["path"][-1]
    shortest = graph.shortest_paths[start][goal]
    yield [[start]] + [[vp] for vp in shortest[1:]]
    yield [[start]] + [[vp] for vp in item["path"][1:]]
    for _ in range(2):
        trajectory, here = [[start]], start
        for _ in range(rng.randint(1, 14)):
            hop = [rng.choice(graph.neighbors(here))]
            while rng.random() < 0.3:
                hop.append(rng.choice(graph.neighbors(hop[-1])))
            trajectory.append(hop)
            here = hop[-1]
        yield trajectory


def test_r4r_metrics_equal_duets_formulas(data_dir):
    items = make_r4r(data_dir, "val_seen")
    connectivity = Connectivity(data_dir, scans=sorted({item["scan"] for item in items}))
    rng = random.Random(0)
    exact_reference = 0
    for item in items:
        graph = connectivity.graph(item["scan"])
        for k, trajectory in enumerate(_trajectories(item, graph, rng)):
            ours = metrics.episode_metrics(graph.shortest_distances, trajectory, item["path"])
            theirs = _duet_eval_item(graph.shortest_distances, trajectory, item["path"])
            assert ours.keys() == theirs.keys()
            for key in ours:
                assert ours[key] == pytest.approx(float(theirs[key]), rel=1e-12, abs=1e-12), (item["path_id"], key)
            if k == 1:  # walking the reference itself is a perfect path
                assert ours["nDTW"] == ours["SDTW"] == 1.0 and ours["CLS"] == pytest.approx(1.0)
                exact_reference += 1
    assert exact_reference == len(items) == 115


def test_shortest_agent_is_perfect_on_r4r_only_where_the_reference_is_shortest(data_dir):
    items = make_r4r(data_dir, "val_seen")
    connectivity = Connectivity(data_dir, scans=sorted({item["scan"] for item in items}))
    perfect, shortest_references = 0, 0
    for item in items:
        graph = connectivity.graph(item["scan"])
        path = graph.shortest_paths[item["path"][0]][item["path"][-1]]
        scores = metrics.episode_metrics(graph.shortest_distances, [[path[0]]] + [[vp] for vp in path[1:]],
                                         item["path"])
        assert scores["success"] == 1.0 and scores["spl"] == 1.0
        perfect += scores["nDTW"] == 1.0
        shortest_references += path == item["path"]
    # On this R2R copy 9 of the 115 joined val_seen paths are themselves shortest (315 of 5,026 on val_unseen).
    assert perfect == shortest_references == 9
