"""``tagavlm outcomes``: where closed-loop episodes go wrong, counted on hand-made results files."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from harness_adapters.analysis.decisions import room_lookup
from harness_adapters.analysis.outcomes import ROWS, episode_outcomes, markdown
from harness_adapters.cli import main
from harness_adapters.synthetic import WorldConfig, generate_world

WORLD = WorldConfig(seed=5, seen_houses=2, unseen_houses=1, train_paths_per_house=4, val_paths_per_house=2)


def _neighbours(root: Path, scan: str) -> dict[str, list[str]]:
    data = json.loads((root / "connectivity" / f"{scan}_connectivity.json").read_text())
    return {item["image_id"]: [data[j]["image_id"] for j, c in enumerate(item["unobstructed"])
                               if c and data[j]["included"]] for item in data if item["included"]}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("outcomes") / "world"
    generate_world(root, WORLD, images=False)
    rooms = room_lookup(root)
    items = json.loads((root / "r2r" / "R2R_train.json").read_text())
    # a path that starts outside the goal's room, so "stopped at the start" never enters it
    item = next(it for it in items if rooms[(it["scan"], it["path"][0])] != rooms[(it["scan"], it["path"][-1])])
    return root, item, rooms


def _record(item, trajectory, success, oracle=0.0, k=0):
    return {"instr_id": f"{item['path_id']}_{k}", "scan": item["scan"], "trajectory": trajectory,
            "metrics": {"success": float(success), "oracle_success": float(oracle), "nav_error": 0.0}}


def _write(path: Path, records) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def test_counts_follow_the_trajectories(world, tmp_path):
    root, item, rooms = world
    gt, scan = item["path"], item["scan"]
    nbrs = _neighbours(root, scan)
    wrong = next(v for v in nbrs[gt[0]] if v != gt[1])  # a first move off the ground truth
    records = [
        _record(item, [[vp] for vp in gt], success=True),  # follows the ground truth
        _record(item, [[gt[0]]], success=False),  # never moves
        _record(item, [[gt[0]], [gt[1]], [gt[0]]], success=False, oracle=1.0),  # one right move, then back
        _record(item, [[gt[0]], [wrong]], success=False),  # wrong first move, stops there
    ]
    report = episode_outcomes(_write(tmp_path / "r.jsonl", records), root)
    goal_room = rooms[(scan, gt[-1])]
    assert (report.episodes, report.failures, report.success) == (4, 3, 1)
    assert report.gt_moves == 4 * (len(gt) - 1)
    assert report.first_move_right == 2
    assert report.gt_moves_followed == (len(gt) - 1) + 0 + 1 + 0
    assert report.stopped_without_moving == 1
    assert report.stopped_short == 3  # every failure made fewer moves than the ground truth's 3+
    assert report.backtracked == 1
    assert report.failed_oracle_success == 1
    entered = [rooms[(scan, gt[1])] == goal_room, rooms[(scan, wrong)] == goal_room]
    assert report.failed_entered_goal_room == sum(entered)
    assert report.failed_ended_in_goal_room == int(entered[1])  # the others end at the start
    # over all episodes: the ground-truth walk enters the goal's room and ends there too
    assert report.entered_goal_room == 1 + sum(entered)
    assert report.stopped_in_entered_goal_room == 1 + int(entered[1])
    assert report.rate("stopped_in_entered_goal_room") == pytest.approx(
        100.0 * (1 + int(entered[1])) / (1 + sum(entered)))
    assert report.rate("success") == pytest.approx(25.0)
    assert report.rate("failed_oracle_success") == pytest.approx(100.0 / 3)
    table = markdown([("agent", report)])
    assert table.splitlines()[0] == "| outcome | of | agent |"
    assert "| success | episodes | 25.0 (1) |" in table
    assert f"| stopped in the goal's room | episodes that entered it | " \
           f"{report.rate('stopped_in_entered_goal_room'):.1f} ({report.stopped_in_entered_goal_room}) |" in table
    assert len(table.splitlines()) == 2 + len(ROWS)
    assert json.loads(json.dumps(report.to_json()))["counts"]["backtracked"] == 1


def test_real_data_has_no_room_rows(world, tmp_path):
    root, item, _ = world
    plain = tmp_path / "plain"
    shutil.copytree(root / "connectivity", plain / "connectivity")
    shutil.copytree(root / "r2r", plain / "r2r")  # no world.json: like real R2R
    report = episode_outcomes(_write(tmp_path / "r.jsonl", [_record(item, [[item["path"][0]]], False)]), plain)
    assert report.failed_entered_goal_room is None and report.rate("failed_entered_goal_room") is None
    assert report.entered_goal_room is None and report.rate("stopped_in_entered_goal_room") is None
    table = markdown([("a", report)])
    assert "goal's room" not in table and "| stopped without moving | episodes | 100.0 (1) |" in table


def test_bad_input_is_named(world, tmp_path):
    root, item, _ = world
    with pytest.raises(FileNotFoundError, match="results file not found"):
        episode_outcomes(tmp_path / "missing.jsonl", root)
    no_metric = {"instr_id": f"{item['path_id']}_0", "scan": item["scan"], "trajectory": [[item["path"][0]]]}
    with pytest.raises(ValueError, match="no success metric"):
        episode_outcomes(_write(tmp_path / "m.jsonl", [no_metric]), root)
    stranger = _record(item, [[item["path"][0]], ["not-a-viewpoint"]], False)
    with pytest.raises(ValueError, match="not-a-viewpoint has no position"):
        episode_outcomes(_write(tmp_path / "s.jsonl", [stranger]), root)
    with pytest.raises(KeyError, match="unknown outcome"):
        episode_outcomes(_write(tmp_path / "ok.jsonl", [_record(item, [[item["path"][0]]], False)]), root).rate("x")


def test_cli_compares_results_files_and_exits_2_on_bad_input(world, tmp_path, capsys):
    root, item, _ = world
    a = _write(tmp_path / "a.jsonl", [_record(item, [[vp] for vp in item["path"]], True)])
    b = _write(tmp_path / "b.jsonl", [_record(item, [[item["path"][0]]], False)])
    out = tmp_path / "outcomes.json"
    code = main(["outcomes", "--results", str(a), "--results", str(b), "--name", "good", "--name", "idle",
                 "--data-dir", str(root), "--output", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| outcome | of | good | idle |" in printed and "| success | episodes | 100.0 (1) | 0.0 (0) |" in printed
    saved = json.loads(out.read_text())
    assert saved["good"]["counts"]["success"] == 1 and saved["idle"]["counts"]["stopped_without_moving"] == 1
    assert main(["outcomes", "--results", str(a), "--name", "x", "--name", "y", "--data-dir", str(root)]) == 2
    assert main(["outcomes", "--results", str(tmp_path / "none.jsonl"), "--data-dir", str(root)]) == 2
    assert "results file not found" in capsys.readouterr().err
