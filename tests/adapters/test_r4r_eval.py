"""``tagavlm eval --dataset r4r``: R4R val_seen made by ``make-r4r``, run and scored as DUET scores it."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.builtin.metrics import aggregate, episode_metrics
from harness_adapters.cli import main
from harness_adapters.datasets import get_dataset
from harness_adapters.datasets.r4r import make_r4r, write_r4r

SPLIT = "val_seen"


@pytest.fixture(scope="module")
def r4r_root(data_dir, tmp_path_factory) -> Path:
    """A data folder with R4R val_seen made from the real R2R val_seen (connectivity and R2R linked)."""
    root = tmp_path_factory.mktemp("r4r_data")
    for sub in ("r2r", "connectivity"):
        (root / sub).symlink_to((data_dir / sub).resolve())
    write_r4r(make_r4r(data_dir, SPLIT), root / "r4r" / f"R4R_{SPLIT}.json")
    return root


def _eval(root: Path, out: Path, agent: str, *extra: str) -> int:
    return main(["eval", "--dataset", "r4r", "--agent", agent, "--split", SPLIT, "--data-dir", str(root),
                 "--output", str(out), "--no-progress", *extra])


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


def test_shortest_agent_scores_sr_100_and_ndtw_100_only_on_shortest_references(r4r_root, tmp_path, capsys):
    assert _eval(r4r_root, tmp_path / "short", "shortest") == 0
    records = _records(tmp_path / "short")
    items = json.loads((r4r_root / "r4r" / f"R4R_{SPLIT}.json").read_text())
    assert len(records) == sum(len(item["instructions"]) for item in items) == 1035
    metrics = json.loads((tmp_path / "short" / "metrics.json").read_text())
    assert metrics["dataset"] == "r4r" and metrics["episodes"] == 1035
    assert metrics["sr"] == 100.0 and metrics["spl"] == 100.0 and metrics["nav_error"] == 0.0
    shortest_refs = {str(item["path_id"]) for item in items if item["path"] == item["shortest_path"]}
    assert len(shortest_refs) == 9  # of the 115 R4R paths of val_seen
    for record in records:
        perfect = record["metrics"]["nDTW"] == 1.0
        assert perfect == (record["instr_id"].rsplit("_", 1)[0] in shortest_refs), record["instr_id"]
    assert "official" not in metrics and "official" not in records[0]
    out = capsys.readouterr().out
    assert "dataset r4r | agent shortest" in out and "nDTW" in out and "CLS" in out


def test_random_agent_metrics_are_duet_metrics_of_its_trajectories(r4r_root, tmp_path):
    assert _eval(r4r_root, tmp_path / "rand", "random", "--set", "max_episodes=120") == 0
    records = _records(tmp_path / "rand")
    connectivity = Connectivity(r4r_root)
    items = {item["instr_id"]: item for item in get_dataset("r4r").load(r4r_root, SPLIT, connectivity)}
    scores = []
    for record in records:
        item = items[record["instr_id"]]
        expected = episode_metrics(connectivity.shortest_distances[item["scan"]], record["trajectory"], item["path"])
        assert record["metrics"] == expected
        scores.append(expected)
    metrics = json.loads((tmp_path / "rand" / "metrics.json").read_text())
    assert {k: metrics[k] for k in aggregate(scores)} == aggregate(scores)
    assert metrics["sr"] < 50.0
    submission = json.loads((tmp_path / "rand" / f"submit_{SPLIT}.json").read_text())
    assert [e["instr_id"] for e in submission] == [r["instr_id"] for r in records]


def test_a_missing_r4r_split_names_the_file_and_the_command_that_makes_it(data_dir, tmp_path, capsys):
    root = tmp_path / "data"
    root.mkdir()
    for sub in ("r2r", "connectivity"):
        (root / sub).symlink_to((data_dir / sub).resolve())
    (root / "r4r").mkdir()
    assert _eval(root, tmp_path / "out", "shortest") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "R4R_val_seen.json" in err[0] and "tagavlm make-r4r" in err[0]
    assert not (tmp_path / "out").exists()


def test_an_r2r_folder_is_not_resumed_as_r4r(r4r_root, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["eval", "--agent", "shortest", "--split", SPLIT, "--data-dir", str(r4r_root), "--output", str(out),
                 "--no-progress", "--set", "max_episodes=5"]) == 0
    assert _eval(r4r_root, out, "shortest", "--set", "max_episodes=5") == 2
    assert "dataset: folder has 'r2r', this run has 'r4r'" in capsys.readouterr().err


def test_an_unknown_dataset_is_one_line_naming_the_choices(tmp_path, capsys):
    assert main(["eval", "--dataset", "rxr", "--output", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["tagavlm eval: error: dataset: unknown dataset 'rxr' (available: r2r, r4r, reverie)"]


def test_a_folder_written_before_the_dataset_field_resumes_as_r2r(r4r_root, tmp_path):
    out = tmp_path / "old"
    args = ["eval", "--agent", "shortest", "--split", SPLIT, "--data-dir", str(r4r_root), "--output", str(out),
            "--no-progress", "--set", "max_episodes=3"]
    assert main(args) == 0
    run = json.loads((out / "run.json").read_text())
    del run["dataset"]
    (out / "run.json").write_text(json.dumps(run))
    before = (out / "results.jsonl").read_bytes()
    assert main(args) == 0
    assert (out / "results.jsonl").read_bytes() == before


@pytest.mark.parametrize("dataset", ["r2r", "r4r", "reverie"])
@pytest.mark.parametrize("split", ["../r2r/R2R_val_seen", "val seen", "a/b"])
def test_a_split_that_is_not_a_safe_id_is_refused_before_it_becomes_a_path(dataset, split, tmp_path, capsys):
    root = tmp_path / "data"
    for sub in (get_dataset(dataset).data_subdir, "connectivity"):
        (root / sub).mkdir(parents=True)
    assert main(["eval", "--dataset", dataset, "--agent", "shortest", "--split", split, "--data-dir", str(root),
                 "--output", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"tagavlm eval: error: split {split!r}: a split name is letters, digits, '_' and '-' "
                   "(it names a file)"]
    assert not (tmp_path / "out").exists()
