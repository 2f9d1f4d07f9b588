"""TopoMap: node order, candidate views, and distances/paths against networkx references.

The reference for distances is computed independently of the map: the observed subgraph is rebuilt
from the walk (every edge between a visited node and its graph neighbours), and for each source a
Dijkstra runs on a directed graph in which only visited nodes (and the source) have outgoing
edges, which is exactly "every intermediate node is visited" (DUET ``FloydGraph``).
"""
from __future__ import annotations

import json
import math
import random
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from tagavlm_plugin.topo_map import UNREACHABLE_DISTANCE_M, CandidateObs, TopoMap

REAL_SCANS_TESTED = 6
WALK_STEPS = 25
SYNTHETIC_GRAPHS = 20


# ---------------------------------------------------------------------------- graph helpers
def load_real_graph(connectivity_dir: Path, scan: str) -> nx.Graph:
    """DESIGN §3: edge (i, j) when i.included and unobstructed[j] and j.included; 3-D metres."""
    with open(connectivity_dir / f"{scan}_connectivity.json", encoding="utf-8") as f:
        items = json.load(f)
    graph = nx.Graph()
    for item in items:
        if item["included"]:
            pose = item["pose"]
            graph.add_node(item["image_id"], position=np.array([pose[3], pose[7], pose[11]], dtype=np.float64))
    for item in items:
        if not item["included"]:
            continue
        for j, ok in enumerate(item["unobstructed"]):
            other = items[j]
            if ok and other["included"]:
                a, b = item["image_id"], other["image_id"]
                pa, pb = graph.nodes[a]["position"], graph.nodes[b]["position"]
                graph.add_edge(a, b, weight=float(np.linalg.norm(pa - pb)))
    return graph


def random_graph(rng: random.Random, n: int, asymmetric: bool = False) -> nx.Graph:
    """Random points with random edges; usually several components (unreachable pairs).

    With ``asymmetric`` a node may not list every graph neighbour as a candidate (MatterSim's
    ``unobstructed`` is not always symmetric), so a newly visited node can bring an edge to an
    already visited node: the case the row relaxation of ``TopoMap.update`` exists for.
    """
    graph = nx.Graph()
    for i in range(n):
        graph.add_node(f"n{i}", position=np.array([rng.uniform(0, 20), rng.uniform(0, 20), rng.uniform(0, 3)]))
    nodes = list(graph.nodes)
    for a in nodes:
        for b in rng.sample(nodes, k=min(3, n)):
            if a != b and rng.random() < 0.6:
                pa, pb = graph.nodes[a]["position"], graph.nodes[b]["position"]
                graph.add_edge(a, b, weight=float(np.linalg.norm(pa - pb)))
    if asymmetric:
        for a in nodes:
            graph.nodes[a]["sees"] = [nb for nb in graph.neighbors(a) if rng.random() < 0.6]
    return graph


def seen_neighbours(graph: nx.Graph, vp: str) -> list[str]:
    return graph.nodes[vp].get("sees", list(graph.neighbors(vp)))


def observe(topo: TopoMap, graph: nx.Graph, vp: str) -> None:
    cands = [
        CandidateObs(nb, tuple(graph.nodes[nb]["position"]), view_index=(i * 7) % 36)
        for i, nb in enumerate(seen_neighbours(graph, vp))
    ]
    topo.update(vp, graph.nodes[vp]["position"], cands)


def random_walk(
    graph: nx.Graph, rng: random.Random, steps: int, teleport_prob: float = 0.0
) -> tuple[TopoMap, list[str]]:
    """Walk forward to candidates, backtrack to visited nodes (global actions), or teleport."""
    topo = TopoMap()
    nodes = sorted(graph.nodes)
    current = rng.choice(nodes)
    visits = [current]
    observe(topo, graph, current)
    for _ in range(steps):
        r = rng.random()
        if r < teleport_prob:
            current = rng.choice(nodes)  # jump anywhere, possibly a new component
        elif r < 0.35 and len(topo.visited) > 1:
            current = rng.choice(topo.history)  # backtrack
        elif topo.candidates:
            current = rng.choice(topo.candidates)
        else:
            continue
        visits.append(current)
        observe(topo, graph, current)
    return topo, visits


def reference_distances(graph: nx.Graph, visits: list[str]) -> dict[str, dict[str, float]]:
    visited = set(visits)
    observed = nx.Graph()
    for v in visited:
        observed.add_node(v)
        for nb in seen_neighbours(graph, v):
            observed.add_edge(v, nb, weight=graph.edges[v, nb]["weight"])
    out = {}
    for src in observed.nodes:
        directed = nx.DiGraph()
        directed.add_nodes_from(observed.nodes)
        for u, v, w in observed.edges(data="weight"):
            if u in visited or u == src:
                directed.add_edge(u, v, weight=w)
            if v in visited or v == src:
                directed.add_edge(v, u, weight=w)
        out[src] = nx.single_source_dijkstra_path_length(directed, src)
    return out


def check_against_reference(topo: TopoMap, graph: nx.Graph, visits: list[str]) -> None:
    ref = reference_distances(graph, visits)
    order = topo.node_order()
    assert set(order) == set(ref)
    matrix = topo.distance_matrix(order)
    assert matrix.dtype == np.float64 and matrix.shape == (len(order), len(order))
    assert np.all(np.isfinite(matrix))
    for i, a in enumerate(order):
        for j, b in enumerate(order):
            expected = ref[a].get(b, math.inf)
            assert topo.distance(a, b) == pytest.approx(expected, abs=1e-9), (a, b)
            assert matrix[i, j] == pytest.approx(UNREACHABLE_DISTANCE_M if math.isinf(expected) else expected, abs=1e-9)
    # Every reachable target: path along observed edges, visited intermediates, length = distance.
    for target in order:
        if math.isinf(topo.distance(topo.current, target)):
            with pytest.raises(ValueError, match="unreachable"):
                topo.path_to(target)
            continue
        path = topo.path_to(target)
        assert (path[-1] == target) if path else (target == topo.current)
        hops = [topo.current] + path
        length = 0.0
        for u, v in zip(hops, hops[1:]):
            assert v in topo.neighbours(u)
            length += topo.neighbours(u)[v]
        assert all(topo.is_visited(v) for v in path[:-1])
        assert length == pytest.approx(topo.distance(topo.current, target), abs=1e-9)
    # Rebuilding from a JSON round trip gives the same distances (independent batch Floyd).
    rebuilt = TopoMap.from_dict(json.loads(json.dumps(topo.to_dict())))
    assert rebuilt.node_order() == order
    np.testing.assert_allclose(rebuilt.distance_matrix(order), matrix, atol=1e-9)


# ---------------------------------------------------------------------------- distances
def test_distances_match_networkx_on_real_connectivity_walks(data_dir: Path) -> None:
    connectivity = data_dir / "connectivity"
    scans = sorted((connectivity / "scans.txt").read_text().split())
    rng = random.Random(0)
    for scan in rng.sample(scans, REAL_SCANS_TESTED):
        graph = load_real_graph(connectivity, scan)
        for seed in range(2):
            topo, visits = random_walk(graph, random.Random(seed), WALK_STEPS)
            check_against_reference(topo, graph, visits)


@pytest.mark.parametrize("asymmetric", [False, True])
def test_distances_match_networkx_on_random_graphs_with_backtracking_and_teleports(asymmetric: bool) -> None:
    rng = random.Random(1)
    for _ in range(SYNTHETIC_GRAPHS):
        graph = random_graph(rng, rng.randint(2, 30), asymmetric)
        topo, visits = random_walk(graph, rng, rng.randint(1, 20), teleport_prob=0.15)
        check_against_reference(topo, graph, visits)


@pytest.mark.parametrize("asymmetric", [False, True])
def test_snapshot_round_trip_keeps_both_distance_tables_exactly(asymmetric: bool) -> None:
    """to_dict -> JSON -> from_dict: the exact and the FloydGraph tables equal the live map's bit for bit,
    on walks with backtracks, teleports and one-way visibility (FloydGraph depends on the stand order)."""
    rng = random.Random(7)
    revisits = differing = 0
    for _ in range(SYNTHETIC_GRAPHS * 2):
        graph = random_graph(rng, rng.randint(2, 30), asymmetric)
        topo, visits = random_walk(graph, rng, rng.randint(1, 20), teleport_prob=0.15)
        state = json.loads(json.dumps(topo.to_dict()))
        rebuilt = TopoMap.from_dict(state)
        order = topo.node_order()
        assert rebuilt.node_order() == order
        np.testing.assert_array_equal(rebuilt.floyd_distance_matrix(order), topo.floyd_distance_matrix(order))
        np.testing.assert_array_equal(rebuilt.distance_matrix(order), topo.distance_matrix(order))
        assert rebuilt.to_dict() == state
        revisits += "stands" in state
        differing += not np.array_equal(topo.floyd_distance_matrix(order), topo.distance_matrix(order))
        if "stands" not in state:
            assert len(set(visits)) == len(visits) and state["visit_order"] == visits
    assert revisits >= 10 and (differing >= 3 or not asymmetric)  # the cases the replay order matters for


def test_snapshot_without_stands_still_loads() -> None:
    """Snapshots written before ``stands`` existed (SAP files) load; a revisit walk's last stand is its current."""
    graph = random_graph(random.Random(3), 25)
    topo, visits = random_walk(graph, random.Random(4), 30)
    state = topo.to_dict()
    assert state["stands"] == visits
    del state["stands"]
    rebuilt = TopoMap.from_dict(state)
    assert rebuilt.current == topo.current and rebuilt.node_order() == topo.node_order()
    # Exact distances up to the summation order (the stand order is lost); FloydGraph's are order-dependent.
    np.testing.assert_allclose(rebuilt.distance_matrix(), topo.distance_matrix(), rtol=0, atol=1e-9)
    bad = dict(topo.to_dict(), stands=visits[:-1] + [visits[0]] if visits[-1] != visits[0] else visits[1:])
    with pytest.raises(ValueError, match="stands"):
        TopoMap.from_dict(bad)


def test_backtracking_walk_is_exercised() -> None:
    """Guard for the tests above: the walk generator really revisits nodes."""
    graph = random_graph(random.Random(3), 25)
    _, visits = random_walk(graph, random.Random(4), 30)
    assert len(set(visits)) < len(visits)


def test_intermediates_must_be_visited() -> None:
    #  a -- b -- c : standing at a, b and c are not linked (b unvisited) until b is visited.
    topo = TopoMap()
    pos = {"a": (0, 0, 0), "b": (1, 0, 0), "c": (2, 0, 0), "d": (0, 5, 0)}
    topo.update("a", pos["a"], [CandidateObs("b", pos["b"], 3), CandidateObs("d", pos["d"], 0)])
    assert topo.distance("b", "d") == pytest.approx(1 + 5)  # through visited a
    with pytest.raises(KeyError, match="'c'"):
        topo.distance("a", "c")
    topo.update("b", pos["b"], [CandidateObs("a", pos["a"], 9), CandidateObs("c", pos["c"], 3)])
    assert topo.distance("a", "c") == pytest.approx(2.0)
    assert topo.distance("c", "d") == pytest.approx(1 + 1 + 5)
    assert topo.path_to("d") == ["a", "d"]
    assert topo.path_to("b") == []


def test_unreachable_pairs_get_the_finite_cap_and_path_to_names_them() -> None:
    topo = TopoMap()
    topo.update("a", (0, 0, 0), [CandidateObs("b", (1, 0, 0), 0)])
    topo.update("x", (50, 0, 0), [CandidateObs("y", (51, 0, 0), 0)])  # teleported: new component
    m = topo.distance_matrix(["a", "b", "x", "y"])
    assert m[0, 2] == UNREACHABLE_DISTANCE_M and m[1, 3] == UNREACHABLE_DISTANCE_M
    assert np.all(np.diag(m) == 0.0)
    assert np.isfinite(m.astype(np.float16)).all()
    assert math.isinf(topo.distance("a", "x"))
    with pytest.raises(ValueError, match="'b' is unreachable"):
        topo.path_to("b")
    with pytest.raises(ValueError, match="unknown target viewpoint 'zzz'"):
        topo.path_to("zzz")
    assert topo.distance_matrix(["a", "x"], unreachable=7.0)[0, 1] == 7.0


# ---------------------------------------------------------------------------- order and views
def _line_episode() -> TopoMap:
    """a - b - c in a line, d seen from both a and b; the walk goes a, b, c, then back to a."""
    pos = {"a": (0, 0, 0), "b": (2, 0, 0), "c": (4, 0, 0), "d": (1, 2, 0)}
    topo = TopoMap()
    topo.update("a", pos["a"], [CandidateObs("b", pos["b"], 15), CandidateObs("d", pos["d"], 13)])
    topo.update(
        "b",
        pos["b"],
        [CandidateObs("a", pos["a"], 21), CandidateObs("c", pos["c"], 15), CandidateObs("d", pos["d"], 23)],
    )
    topo.update("c", pos["c"], [CandidateObs("b", pos["b"], 21)])
    topo.update("a", pos["a"], [CandidateObs("b", pos["b"], 15), CandidateObs("d", pos["d"], 13)])
    return topo


def test_node_order_puts_current_last_after_backtracking() -> None:
    topo = _line_episode()
    assert topo.current == "a"
    assert topo.visited == ["b", "c", "a"]
    assert topo.history == ["b", "c"]
    assert topo.candidates == ["d"]
    assert topo.node_order() == ["b", "c", "a", "d"]
    assert [topo.kind(v) for v in topo.node_order()] == ["visited", "visited", "current", "candidate"]


def test_candidate_views_in_visit_order_of_the_observers() -> None:
    topo = _line_episode()
    assert topo.candidate_views("d") == [("a", 13), ("b", 23)]
    assert topo.candidate_views("c") == [("b", 15)]
    assert topo.neighbours("b") == pytest.approx({"a": 2.0, "c": 2.0, "d": math.hypot(1, 2)})
    assert topo.path_to("c") == ["b", "c"]


def test_self_candidate_ignored_and_bad_inputs_named() -> None:
    topo = TopoMap()
    topo.update("a", (0, 0, 0), [CandidateObs("a", (0, 0, 0), 0), CandidateObs("b", (3, 4, 0), 1)])
    assert topo.neighbours("a") == {"b": 5.0}
    with pytest.raises(ValueError, match=r"CandidateObs\(q\).position"):
        CandidateObs("q", (1.0, 2.0), 0)
    with pytest.raises(ValueError, match="view_index"):
        CandidateObs("q", (1.0, 2.0, 3.0), 1.5)
    with pytest.raises(ValueError, match=r"TopoMap.update\(c\).position"):
        topo.update("c", (0, float("nan"), 0), [])
    with pytest.raises(ValueError, match="missing key 'edges'"):
        TopoMap.from_dict({"version": 1, "nodes": [], "visit_order": [], "current": None, "seen_from": {}})


def test_copy_is_independent_snapshot() -> None:
    topo = _line_episode()
    snap = topo.copy()
    before = snap.distance_matrix()
    topo.update("d", (1, 2, 0), [CandidateObs("e", (1, 9, 0), 3)])
    assert snap.node_order() == ["b", "c", "a", "d"]
    np.testing.assert_array_equal(snap.distance_matrix(), before)
    assert "e" in topo and "e" not in snap


def test_matrix_growth_beyond_initial_capacity() -> None:
    topo = TopoMap()
    for i in range(80):  # a long corridor: 81 nodes > initial capacity
        topo.update(f"v{i}", (float(i), 0, 0), [CandidateObs(f"v{i + 1}", (float(i + 1), 0, 0), 0)])
    assert topo.distance("v0", "v80") == pytest.approx(80.0)
    assert topo.path_to("v0") == [f"v{i}" for i in range(78, -1, -1)]
