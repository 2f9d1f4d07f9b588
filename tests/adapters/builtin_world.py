"""A tiny hand-made data dir in the real layout (``r2r/``, ``connectivity/``) for built-in harness tests.

Two scans: ``star``, a viewpoint ``O`` at the origin with neighbours at hand-picked angles (the
golden candidate table is computed by hand from these positions), and ``grid``, a 4x4 grid with
2 m spacing and 4-neighbour edges (plus one excluded viewpoint), which carries the episodes.
"""
from __future__ import annotations

import json
import random
from pathlib import Path

import networkx as nx

STAR_POSITIONS = {
    "O": (0.0, 0.0, 0.0),
    "A": (0.0, 1.0, 0.0),  # heading 0, level
    "H": (0.1, 1.0, 0.0),  # heading 5.71 deg, level
    "E": (0.5, 1.0, 0.0),  # heading 26.57 deg
    "G": (0.0, 3.0, 1.0),  # heading 0, up 18.43 deg
    "B": (1.0, 0.0, 0.0),  # heading 90 deg
    "C": (0.0, -2.0, -2.0),  # heading 180 deg, down 45 deg
    "D": (-1.0, 1.0, 0.0),  # heading 315 deg
    "X": (0.0, -1.0, 0.0),  # excluded from the graph (included = false)
}
STAR_EDGES = [("O", v) for v in "AHEGBCDX"] + [("A", "E")]
GRID_SIZE = 4
GRID_SPACING_M = 2.0


def _identity_pose(x: float, y: float, z: float) -> list[float]:
    return [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0]


def _connectivity(positions: dict[str, tuple], edges: list[tuple[str, str]], excluded: set[str]) -> list[dict]:
    names = list(positions)
    items = []
    for name in names:
        linked = {b for a, b in edges if a == name} | {a for a, b in edges if b == name}
        items.append({
            "image_id": name,
            "pose": _identity_pose(*positions[name]),
            "included": name not in excluded,
            "visible": [other in linked for other in names],
            "unobstructed": [other in linked for other in names],
            "height": 1.5,
        })
    return items


def grid_positions() -> dict[str, tuple]:
    pos = {
        f"g{r}{c}": (c * GRID_SPACING_M, r * GRID_SPACING_M, 0.0) for r in range(GRID_SIZE) for c in range(GRID_SIZE)
    }
    pos["gX"] = (-GRID_SPACING_M, 0.0, 0.0)
    return pos


def grid_edges() -> list[tuple[str, str]]:
    edges = []
    for r in range(GRID_SIZE):
        for c in range(GRID_SIZE):
            if c + 1 < GRID_SIZE:
                edges.append((f"g{r}{c}", f"g{r}{c + 1}"))
            if r + 1 < GRID_SIZE:
                edges.append((f"g{r}{c}", f"g{r + 1}{c}"))
    edges.append(("g00", "gX"))
    return edges


def write_world(root: Path, n_paths: int = 20, seed: int = 0) -> Path:
    """Write the tiny world under ``root``; split ``val_tiny`` has ``n_paths`` paths x 3 instructions."""
    conn = root / "connectivity"
    conn.mkdir(parents=True, exist_ok=True)
    (root / "r2r").mkdir(parents=True, exist_ok=True)
    (conn / "star_connectivity.json").write_text(json.dumps(_connectivity(STAR_POSITIONS, STAR_EDGES, {"X"})))
    (conn / "grid_connectivity.json").write_text(json.dumps(_connectivity(grid_positions(), grid_edges(), {"gX"})))
    (conn / "scans.txt").write_text("star\ngrid\n")
    graph = nx.Graph()
    graph.add_edges_from(e for e in grid_edges() if "gX" not in e)
    rng = random.Random(seed)
    nodes = sorted(graph.nodes)
    items, test_items = [], []
    for path_id in range(n_paths):
        while True:
            a, b = rng.sample(nodes, 2)
            path = nx.shortest_path(graph, a, b)
            if 3 <= len(path) <= 5:
                break
        heading = rng.uniform(0.0, 6.28)
        instructions = [f"walk from {a} to {b}, take {k}" for k in range(3)]
        items.append({"distance": GRID_SPACING_M * (len(path) - 1), "scan": "grid", "path_id": path_id,
                      "path": path, "heading": heading, "instructions": instructions})
        test_items.append({"scan": "grid", "path_id": 1000 + path_id, "path": [a], "heading": heading,
                           "instructions": instructions})
    (root / "r2r" / "R2R_val_tiny.json").write_text(json.dumps(items))
    (root / "r2r" / "R2R_test_tiny.json").write_text(json.dumps(test_items))
    return root
