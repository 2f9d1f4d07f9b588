"""``tagavlm eval --dataset reverie``: real REVERIE val_unseen scored as DUET's ``reverie/env.py`` scores it."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness_adapters.cli import main
from harness_adapters.datasets import get_dataset
from harness_adapters.datasets.reverie import NO_OBJECT

SPLIT = "val_unseen"


@pytest.fixture(scope="module")
def reverie_root(data_dir) -> Path:
    if not (data_dir / "reverie" / "BBoxes.json").is_file():
        pytest.skip(f"REVERIE data not found at {data_dir / 'reverie'}; set TAGAVLM_DATA_DIR to a folder with "
                    "reverie/, r2r/ and connectivity/")
    return data_dir


def _eval(root: Path, out: Path, agent: str, *extra: str) -> int:
    return main(["eval", "--dataset", "reverie", "--agent", agent, "--split", SPLIT, "--data-dir", str(root),
                 "--output", str(out), "--no-progress", *extra])


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


def test_shortest_with_the_oracle_object_scores_100_on_every_instruction(reverie_root, tmp_path, capsys):
    out = tmp_path / "oracle"
    assert _eval(reverie_root, out, "shortest", "--set", "agent_options.oracle_object=true") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 3521 and metrics["dataset"] == "reverie"
    for key in ("sr", "oracle_sr", "spl", "rgs", "rgspl"):
        assert metrics[key] == 100.0, key
    records = _records(out)
    submission = json.loads((out / f"submit_{SPLIT}.json").read_text())
    assert [e["instr_id"] for e in submission] == [r["instr_id"] for r in records]
    assert all(e["predObjId"] == int(r["pred_obj_id"]) for e, r in zip(submission, records))
    shown = capsys.readouterr().out
    assert "dataset reverie | agent shortest" in shown and "RGS" in shown and "RGSPL" in shown


def test_random_walk_and_object_score_well_below_and_as_the_dataset_rescores(reverie_root, tmp_path):
    out = tmp_path / "random"
    assert _eval(reverie_root, out, "random", "--set", "max_episodes=400") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sr"] < 20 and metrics["rgs"] < 10
    records = _records(out)
    assert any(r["pred_obj_id"] is None for r in records) and any(r["pred_obj_id"] for r in records)
    dataset = get_dataset("reverie")
    from harness_adapters.builtin.connectivity import Connectivity
    from harness_adapters.builtin.env import R2RBatchEnv

    connectivity = Connectivity(reverie_root)
    items = dataset.load(reverie_root, SPLIT, connectivity)
    env = R2RBatchEnv(reverie_root, SPLIT, connectivity=connectivity, episodes=items,
                      object_boxes=dataset.object_boxes(reverie_root))
    rescored = [dict(r, **dataset.score(env, env.by_instr_id[r["instr_id"]], r)) for r in records]
    assert {k: metrics[k] for k in dataset.aggregate(rescored)} == dataset.aggregate(rescored)
    submission = json.loads((out / f"submit_{SPLIT}.json").read_text())
    assert {e["predObjId"] for e in submission if e["instr_id"] in
            {r["instr_id"] for r in records if r["pred_obj_id"] is None}} == {NO_OBJECT}


def test_an_edited_prediction_is_refused_on_resume(reverie_root, tmp_path, capsys):
    out = tmp_path / "edit"
    args = ("--set", "max_episodes=20")
    assert _eval(reverie_root, out, "random", *args) == 0
    lines = (out / "results.jsonl").read_text().splitlines()
    record = json.loads(lines[3])
    record["pred_obj_id"] = "999999"  # an object nobody sees from there
    lines[3] = json.dumps(record)
    (out / "results.jsonl").write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert _eval(reverie_root, out, "random", *args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and record["instr_id"] in err[0] and "not an object visible" in err[0]


def test_a_missing_boxes_file_is_one_line_naming_it(reverie_root, tmp_path, capsys):
    root = tmp_path / "data"
    (root / "reverie").mkdir(parents=True)
    for sub in ("r2r", "connectivity"):
        (root / sub).symlink_to((reverie_root / sub).resolve())
    (root / "reverie" / f"REVERIE_{SPLIT}.json").symlink_to(
        (reverie_root / "reverie" / f"REVERIE_{SPLIT}.json").resolve())
    assert _eval(root, tmp_path / "out", "shortest") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "BBoxes.json" in err[0]
    assert not (tmp_path / "out").exists()
