"""``tagavlm make-r4r``: R4R joins recomputed from first principles, the published counts, bad input."""
from __future__ import annotations

import errno
import heapq
import json
import math
from pathlib import Path

import pytest

from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.builtin.episodes import load_episodes_file
from harness_adapters.cli import main
from harness_adapters.datasets.r4r import JOIN_DISTANCE_M, make_r4r
from tests.adapters.builtin_world import GRID_SPACING_M, write_world

R4R_FIELDS = {"path", "distance", "instructions", "heading", "path_id", "scan", "shortest_path",
              "shortest_path_distance", "first_path_id", "second_path_id"}


def _grid_distance(a: str, b: str) -> float:
    """Geodesic metres on the full 4x4 grid of builtin_world (every 4-neighbour edge): Manhattan."""
    (ra, ca), (rb, cb) = (int(a[1]), int(a[2])), (int(b[1]), int(b[2]))
    return GRID_SPACING_M * (abs(ra - rb) + abs(ca - cb))


def _dijkstra(connectivity_file, source: str) -> dict[str, float]:
    """Geodesic metres from ``source``, straight from the JSON (DUET's edge rule), with a heap."""
    items = json.loads(connectivity_file.read_text())
    names = [item["image_id"] for item in items]
    position = {item["image_id"]: [item["pose"][k] for k in (3, 7, 11)] for item in items}
    adjacency: dict[str, set[str]] = {name: set() for name in names}
    for item in items:
        if not item["included"]:
            continue
        for j, free in enumerate(item["unobstructed"]):
            if free and items[j]["included"]:
                adjacency[item["image_id"]].add(names[j])
                adjacency[names[j]].add(item["image_id"])
    best = {source: 0.0}
    heap = [(0.0, source)]
    while heap:
        d, node = heapq.heappop(heap)
        if d > best[node]:
            continue
        for other in adjacency[node]:
            nd = d + math.dist(position[node], position[other])
            if nd < best.get(other, math.inf):
                best[other] = nd
                heapq.heappush(heap, (nd, other))
    return best


def test_grid_joins_follow_the_published_procedure(tmp_path):
    root = write_world(tmp_path / "data", n_paths=20)
    r2r = json.loads((root / "r2r" / "R2R_val_tiny.json").read_text())
    joined = make_r4r(root, "val_tiny")
    expected_pairs = [(a, b) for a in r2r for b in r2r
                      if _grid_distance(a["path"][-1], b["path"][0]) <= JOIN_DISTANCE_M]
    assert 0 < len(joined) == len(expected_pairs) < len(r2r) ** 2
    graph = Connectivity(root).graph("grid")
    for k, (item, (first, second)) in enumerate(zip(joined, expected_pairs)):
        assert set(item) == R4R_FIELDS
        assert item["path_id"] == k and item["scan"] == "grid"
        assert (item["first_path_id"], item["second_path_id"]) == (first["path_id"], second["path_id"])
        gap = _grid_distance(first["path"][-1], second["path"][0])
        # first[:-1] + shortest(end, start) + second[1:]: a walk of len(first) + len(second) - 1 + gap hops.
        assert item["path"][:len(first["path"]) - 1] == first["path"][:-1]
        assert item["path"][len(item["path"]) - len(second["path"]) + 1:] == second["path"][1:]
        assert len(item["path"]) == len(first["path"]) + len(second["path"]) - 1 + round(gap / GRID_SPACING_M)
        assert all(graph.is_edge(a, b) for a, b in zip(item["path"][:-1], item["path"][1:]))
        assert item["distance"] == pytest.approx(first["distance"] + gap + second["distance"], abs=1e-9)
        assert item["instructions"] == [x + y for x in first["instructions"] for y in second["instructions"]]
        assert item["heading"] == first["heading"]
        assert item["shortest_path"][0] == first["path"][0] and item["shortest_path"][-1] == second["path"][-1]
        assert item["shortest_path_distance"] == pytest.approx(
            _grid_distance(first["path"][0], second["path"][-1]), abs=1e-9)
        assert len(item["shortest_path"]) == round(item["shortest_path_distance"] / GRID_SPACING_M) + 1


def test_threshold_is_inclusive_and_configurable(tmp_path):
    root = write_world(tmp_path / "data", n_paths=20)
    at_two = make_r4r(root, "val_tiny", distance_threshold=GRID_SPACING_M)  # grid gaps are 0, 2, 4, ... m
    assert len(at_two) == len(make_r4r(root, "val_tiny"))
    touching = make_r4r(root, "val_tiny", distance_threshold=0.0)
    assert 0 < len(touching) < len(at_two)
    by_id = {item["path_id"]: item for item in json.loads((root / "r2r" / "R2R_val_tiny.json").read_text())}
    for item in touching:  # a zero gap: the bridge is the one shared viewpoint
        first, second = by_id[item["first_path_id"]], by_id[item["second_path_id"]]
        assert first["path"][-1] == second["path"][0]
        assert item["path"] == first["path"] + second["path"][1:]


def test_val_seen_gives_the_published_counts_and_correct_joins(data_dir, tmp_path):
    out = tmp_path / "R4R_val_seen.json"
    assert main(["make-r4r", "--data-dir", str(data_dir), "--split", "val_seen", "--output", str(out)]) == 0
    joined = json.loads(out.read_text())
    assert (len(joined), sum(len(item["instructions"]) for item in joined)) == (115, 1035)
    # Every ordered pair within 3 m end to start, found with an independent Dijkstra on the raw JSON.
    r2r = json.loads((data_dir / "r2r" / "R2R_val_seen.json").read_text())
    tables: dict[tuple[str, str], dict[str, float]] = {}

    def geodesic(scan: str, a: str, b: str) -> float:
        if (scan, a) not in tables:
            tables[scan, a] = _dijkstra(data_dir / "connectivity" / f"{scan}_connectivity.json", a)
        return tables[scan, a].get(b, math.inf)

    by_scan: dict[str, list[dict]] = {}
    for item in r2r:
        by_scan.setdefault(item["scan"], []).append(item)
    pairs = [(a, b) for scan, items in by_scan.items() for a in items for b in items
             if geodesic(scan, a["path"][-1], b["path"][0]) <= JOIN_DISTANCE_M]
    assert [(item["first_path_id"], item["second_path_id"]) for item in joined] == \
        [(a["path_id"], b["path_id"]) for a, b in pairs]
    for item, (first, second) in list(zip(joined, pairs))[::7]:  # a sample, field by field
        gap = geodesic(item["scan"], first["path"][-1], second["path"][0])
        assert item["distance"] == pytest.approx(first["distance"] + gap + second["distance"], rel=1e-12)
        assert item["shortest_path_distance"] == pytest.approx(
            geodesic(item["scan"], first["path"][0], second["path"][-1]), rel=1e-12)
        bridge = item["path"][len(first["path"]) - 1:len(item["path"]) - len(second["path"]) + 1]
        assert bridge[0] == first["path"][-1] and bridge[-1] == second["path"][0]
        bridge_length = sum(geodesic(item["scan"], a, b) for a, b in zip(bridge[:-1], bridge[1:]))
        assert bridge_length == pytest.approx(gap, rel=1e-12)
        assert item["instructions"][4] == first["instructions"][1] + second["instructions"][1]
    # The file is an R2R-format annotation file whose every path is a walk on the graph.
    episodes = load_episodes_file(out, Connectivity(data_dir, scans=sorted(by_scan)))
    assert len(episodes) == 1035


def _run(args, capsys):
    code = main(["make-r4r", *args])
    return code, capsys.readouterr().err


def test_existing_output_is_refused_unless_overwrite(tmp_path, capsys):
    root = write_world(tmp_path / "data")
    out = tmp_path / "r4r.json"
    out.write_text("keep me")
    code, err = _run(["--data-dir", str(root), "--split", "val_tiny", "--output", str(out)], capsys)
    assert code == 2 and err.count("\n") == 1 and "--overwrite" in err and str(out) in err
    assert out.read_text() == "keep me"
    code, _ = _run(["--data-dir", str(root), "--split", "val_tiny", "--output", str(out), "--overwrite"], capsys)
    assert code == 0 and json.loads(out.read_text())[0]["path_id"] == 0


@pytest.mark.parametrize("case", ["folder", "test_split", "unknown_split", "no_data", "bad_scan", "negative"])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, case):
    root = write_world(tmp_path / "data")
    out = tmp_path / "out" / "r4r.json"
    split, extra, expected = "val_tiny", [], ""
    if case == "folder":
        out.mkdir(parents=True)
        expected = "is a folder"
    elif case == "test_split":
        split, expected = "test_tiny", "no 'distance'"
    elif case == "unknown_split":
        split, expected = "nope", "unknown split 'nope'"
    elif case == "no_data":
        root, expected = tmp_path / "missing", "not found"
    elif case == "bad_scan":
        items = json.loads((root / "r2r" / "R2R_val_tiny.json").read_text())
        items[3]["scan"] = "../../etc"
        (root / "r2r" / "R2R_val_tiny.json").write_text(json.dumps(items))
        expected = "'scan' must be a scan id"
    elif case == "negative":
        extra, expected = ["--distance-threshold", "-1"], "--distance-threshold"
    code, err = _run(["--data-dir", str(root), "--split", split, "--output", str(out), *extra], capsys)
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("tagavlm make-r4r: error: ") and expected in err
    assert not out.is_file()


def test_full_disk_leaves_no_file(tmp_path, capsys, monkeypatch):
    root = write_world(tmp_path / "data")
    out = tmp_path / "r4r.json"

    real_write_bytes = Path.write_bytes

    def full_disk(self, data):  # half the file lands, then the disk is full
        real_write_bytes(self, data[:len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", full_disk)
    code, err = _run(["--data-dir", str(root), "--split", "val_tiny", "--output", str(out)], capsys)
    assert code == 2 and err.count("\n") == 1 and "No space left" in err and str(out) in err
    assert list(tmp_path.glob("r4r.json*")) == []
