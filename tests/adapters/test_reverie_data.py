"""REVERIE data layer: annotations and object boxes validated whole, DUET's metrics, the submission."""
from __future__ import annotations

import json
import random

import pytest

from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.builtin.episodes import AnnotationError
from harness_adapters.builtin.submission import SubmissionError
from harness_adapters.datasets import reverie as rv
from tagavlm_plugin.errors import is_user_error, user_message
from tests.adapters.builtin_world import write_world


# ----------------------------------------------------------------------------- a tiny REVERIE world
def _tiny(tmp_path, mutate_boxes=None, mutate_items=None):
    """The builtin grid scan with three objects: 7 seen from g33/g32, 8 from g00, 9 listed but never seen."""
    root = write_world(tmp_path / "data")
    boxes = {
        "grid_g33": {"7": {"name": "lamp", "visible_pos": [12, 13], "bbox2d": [[10, 20, 30, 40], [0, 0, 100, 90]]},
                     "9": {"name": "rug", "visible_pos": [], "bbox2d": []}},
        "grid_g32": {"7": {"name": "lamp", "visible_pos": [5], "bbox2d": [[600, 400, 40, 80]]}},
        "grid_g00": {"8": {"name": "sofa", "visible_pos": [0], "bbox2d": [[1, 1, 5, 5]]}},
    }
    items = [
        {"id": "11_7", "path_id": 11, "objId": 7, "scan": "grid", "path": ["g00", "g01", "g11"], "heading": 0.5,
         "distance": 4.0, "instructions": ["find the lamp", "go to the lamp"]},
        {"id": "12_8", "path_id": 12, "objId": 8, "scan": "grid", "path": ["g22", "g12"], "heading": 1.0,
         "distance": 2.0, "instructions": ["the sofa"]},
    ]
    if mutate_boxes:
        mutate_boxes(boxes)
    if mutate_items:
        mutate_items(items)
    folder = root / "reverie"
    folder.mkdir()
    (folder / rv.BBOXES_FILE).write_text(json.dumps(boxes))
    (folder / "REVERIE_val_tiny.json").write_text(json.dumps(items))
    return root


def _load(root):
    boxes = rv.load_object_boxes(root / "reverie" / rv.BBOXES_FILE)
    return rv.load_reverie_episodes(rv.split_file(root, "val_tiny"), Connectivity(root), boxes), boxes


def test_tiny_episodes_ids_goals_and_crops(tmp_path):
    episodes, boxes = _load(_tiny(tmp_path))
    assert [e["instr_id"] for e in episodes] == ["11_7_0", "11_7_1", "12_8_0"]
    assert episodes[0]["goal_viewpoints"] == ["g33", "g32"] and episodes[2]["goal_viewpoints"] == ["g00"]
    assert episodes[0]["obj_id"] == "7"
    lamp = boxes.visible("grid", "g33")["7"]
    assert lamp.largest_sighting() == rv.Sighting(13, (0.0, 0.0, 100.0, 90.0))
    assert set(boxes.visible("grid", "g33")) == {"7"}  # the rug is listed but not visible
    assert boxes.is_listed("grid", "9") and boxes.goal_viewpoints("grid", 9) == []


@pytest.mark.parametrize("case, expected", [
    ("visible_nowhere", "object 9 of scan grid is visible from no viewpoint"),
    ("unknown_object", "object 42 of scan grid is not in"),
    ("box_outside", "lies outside the 640 x 480 view"),
    ("lengths", "2 'visible_pos' entries but 1 'bbox2d' boxes"),
    ("unsafe_key", "is not '{scan}_{viewpoint}'"),
    ("bad_view", "must be a view index 0-35"),
    ("bad_obj_id", "'objId' must be an integer object id"),
    ("duplicate", "11_7 repeats item #0"),
    ("off_graph_goal", "object 8 of scan grid is visible only from viewpoints off the navigation graph (gZZ)"),
])
def test_bad_input_is_refused_naming_file_and_item(tmp_path, case, expected):
    def boxes(b):
        if case == "box_outside":
            b["grid_g32"]["7"]["bbox2d"] = [[620, 400, 40, 80]]
        elif case == "lengths":
            b["grid_g33"]["7"]["bbox2d"].pop()
        elif case == "unsafe_key":
            b["../x_g00"] = {}
        elif case == "bad_view":
            b["grid_g00"]["8"]["visible_pos"] = [36]
        elif case == "off_graph_goal":
            b["grid_gZZ"] = b.pop("grid_g00")

    def items(i):
        if case == "visible_nowhere":
            i[1]["objId"] = 9
        elif case == "unknown_object":
            i[1]["objId"] = 42
        elif case == "bad_obj_id":
            i[1]["objId"] = "../7"
        elif case == "duplicate":
            i.append(dict(i[0]))

    root = _tiny(tmp_path, boxes, items)
    with pytest.raises(AnnotationError) as info:
        _load(root)
    message = user_message(info.value)
    assert is_user_error(info.value) and "\n" not in message and expected in message
    assert "reverie" in message  # names the file (the boxes or the annotations)


def test_missing_boxes_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="BBoxes.json"):
        rv.load_object_boxes(tmp_path / "BBoxes.json")


def test_unknown_split_names_the_available_ones(tmp_path):
    with pytest.raises(ValueError, match=r"available: val_tiny"):
        rv.split_file(_tiny(tmp_path), "val_nope")


# ----------------------------------------------------------------------------- DUET's formulas
def _duet_replica(shortest_distances, pred_path, pred_objid, gt_path, gt_objid, obj2vps, scan):
    """DUET ``reverie/env.py`` ``_eval_item``, restated formula by formula (numpy-free)."""
    path = sum(pred_path, [])
    lengths = sum(shortest_distances[a][b] for a, b in zip(path[:-1], path[1:]))
    gt_lengths = sum(shortest_distances[a][b] for a, b in zip(gt_path[:-1], gt_path[1:]))
    goal_viewpoints = set(obj2vps[f"{scan}_{gt_objid}"])
    success = float(path[-1] in goal_viewpoints)
    rgs = str(pred_objid) == str(gt_objid)
    return {"action_steps": len(pred_path) - 1, "trajectory_steps": len(path) - 1, "trajectory_lengths": lengths,
            "success": success, "oracle_success": float(any(x in goal_viewpoints for x in path)),
            "spl": success * gt_lengths / max(lengths, gt_lengths, 0.01),
            "rgs": float(rgs), "rgspl": rgs * gt_lengths / max(lengths, gt_lengths, 0.01)}


def _obj2vps(path):
    """DUET ``load_obj2vps`` restated."""
    out: dict[str, list[str]] = {}
    for scanvp, value in json.loads(path.read_text()).items():
        scan, vp = scanvp.split("_")
        for objid, info in value.items():
            if info["visible_pos"]:
                out.setdefault(f"{scan}_{objid}", []).append(vp)
    return out


@pytest.fixture(scope="module")
def reverie_val_unseen(data_dir):
    root = data_dir / rv.REVERIE_DIRNAME
    if not (root / rv.BBOXES_FILE).is_file():
        pytest.skip(f"REVERIE data not found under {root}; put BBoxes.json and REVERIE_*.json there")
    boxes = rv.load_object_boxes(root / rv.BBOXES_FILE)
    connectivity = Connectivity(data_dir)
    return rv.load_reverie_episodes(rv.split_file(data_dir, "val_unseen"), connectivity, boxes), connectivity, boxes


def test_real_split_sizes_and_ids(data_dir, reverie_val_unseen):
    episodes, connectivity, boxes = reverie_val_unseen
    assert len(episodes) == 3521
    assert all(e["instr_id"].startswith(f"{e['path_id']}_{e['obj_id']}_") for e in episodes)
    test = rv.load_reverie_episodes(rv.split_file(data_dir, "test"), connectivity, boxes)
    assert len(test) == 6292 and "obj_id" not in test[0] and test[0]["instr_id"].count("_") == 1
    # DUET's obj2vps, recomputed from the raw file, gives the same goals in the same order.
    obj2vps = _obj2vps(data_dir / rv.REVERIE_DIRNAME / rv.BBOXES_FILE)
    assert all(e["goal_viewpoints"] == obj2vps[f"{e['scan']}_{e['obj_id']}"] for e in episodes)


def test_shortest_to_nearest_goal_with_the_oracle_object_scores_100(reverie_val_unseen):
    episodes, connectivity, _ = reverie_val_unseen
    per = []
    for e in episodes:
        graph = connectivity.graph(e["scan"])
        start = e["path"][0]
        goal = min(e["goal_viewpoints"], key=lambda vp: graph.distance(start, vp))
        trajectory = [[start]] + [[vp] for vp in graph.shortest_paths[start][goal][1:]]
        per.append(rv.episode_metrics(graph.shortest_distances, trajectory, e["path"], e["goal_viewpoints"],
                                      e["obj_id"], e["obj_id"]))
    summary = rv.aggregate(per)
    assert list(summary) == list(rv.REVERIE_KEYS)
    assert summary["sr"] == summary["oracle_sr"] == summary["rgs"] == 100.0
    assert summary["spl"] == summary["rgspl"] == 100.0  # the nearest goal is never farther than the path's end


def test_metrics_equal_duets_formulas_on_random_walks(data_dir, reverie_val_unseen):
    episodes, connectivity, _ = reverie_val_unseen
    obj2vps = _obj2vps(data_dir / rv.REVERIE_DIRNAME / rv.BBOXES_FILE)
    rng = random.Random(0)
    outcomes = set()
    for e in rng.sample(episodes, 300):
        graph = connectivity.graph(e["scan"])
        trajectory, here = [[e["path"][0]]], e["path"][0]
        for _ in range(rng.randint(0, 8)):
            hop = [rng.choice(graph.neighbors(here))]
            if rng.random() < 0.3:  # a multi-hop decision (a backtrack in DUET's nested paths)
                hop.append(rng.choice(graph.neighbors(hop[-1])))
            trajectory.append(hop)
            here = hop[-1]
        pred = rng.choice([e["obj_id"], int(e["obj_id"]), "0", None])  # DUET compares as strings
        ours = rv.episode_metrics(graph.shortest_distances, trajectory, e["path"], e["goal_viewpoints"], pred,
                                  e["obj_id"])
        theirs = _duet_replica(graph.shortest_distances, trajectory, pred, e["path"], e["obj_id"], obj2vps, e["scan"])
        assert ours.keys() == theirs.keys()
        for key in ours:
            assert ours[key] == pytest.approx(theirs[key], rel=1e-12, abs=1e-12), key
        outcomes.add((ours["success"], ours["rgs"]))
    assert len(outcomes) >= 3  # successes and failures, grounded and not, were all exercised


# ----------------------------------------------------------------------------- the submission
def test_submission_entries_are_validated(tmp_path):
    root = _tiny(tmp_path)
    episodes, _ = _load(root)
    connectivity = Connectivity(root)
    entries = [rv.submission_entry(e["instr_id"], [[e["path"][0], 0.0, 0.0]], None) for e in episodes]
    assert entries[0]["predObjId"] == rv.NO_OBJECT
    rv.validate_submission_entries(entries, episodes, connectivity)
    entries[1]["predObjId"] = "7"
    with pytest.raises(SubmissionError, match="'predObjId' must be an object id"):
        rv.validate_submission_entries(entries, episodes, connectivity)
    entries[1] = rv.submission_entry(episodes[1]["instr_id"], [["g00", 0, 0], ["g22", 0, 0]], 7)
    with pytest.raises(SubmissionError, match="not an edge"):
        rv.validate_submission_entries(entries, episodes, connectivity)
