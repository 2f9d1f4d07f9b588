"""``tagavlm compare`` / ``plot`` / ``outcomes`` on REVERIE and R4R.

REVERIE: hand-made records on real val_unseen episodes (skipped without ``../shared/data/reverie``),
the expected numbers computed here from first principles (``BBoxes.json`` read directly: success is
stopping where the target is visible; RGS is naming it), for our run folders, DUET's REVERIE
predictions (``pred_objid``) and leaderboard submissions (``predObjId``, -1 = none); and the
refusals. R4R: an R4R file made from R2R val_seen into a temporary data folder (symlinks to the real
``r2r/`` and ``connectivity/``), compared, plotted and counted.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from harness_adapters.analysis.compare import compare, load_results, to_markdown, write_outputs
from harness_adapters.analysis.outcomes import episode_outcomes, markdown
from harness_adapters.analysis.plotting import COLOURS, draw_episode_map, episode_maps_from_results
from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.datasets import get_dataset
from harness_adapters.datasets.r4r import make_r4r, write_r4r
from tagavlm_plugin.config_utils import ConfigError
from tests.reliability.fuzzing import run_cli

SPLIT = "val_unseen"
EPISODES = 24
"""REVERIE val_unseen episodes used (the first ones of the file, several paths and objects)."""


@pytest.fixture(scope="module")
def reverie(data_dir):
    if not (data_dir / "reverie" / "BBoxes.json").is_file():
        pytest.skip(f"REVERIE data not found under {data_dir / 'reverie'}; set TAGAVLM_DATA_DIR")
    connectivity = Connectivity(data_dir)
    episodes = get_dataset("reverie").load(data_dir, SPLIT, connectivity)[:EPISODES]
    boxes = json.loads((data_dir / "reverie" / "BBoxes.json").read_text())
    goals = {}
    for episode in episodes:  # first principles: the viewpoints whose boxes list the object as visible
        scan, obj = episode["scan"], episode["obj_id"]
        goals[episode["instr_id"]] = [key.split("_", 1)[1] for key, objects in boxes.items()
                                      if key.split("_", 1)[0] == scan and objects.get(obj, {}).get("visible_pos")]
    return SimpleNamespace(root=data_dir, episodes=episodes, goals=goals, boxes=boxes, connectivity=connectivity)


def _length(connectivity, scan, path):
    distances = connectivity.graph(scan).shortest_distances
    return float(sum(distances[a][b] for a, b in zip(path[:-1], path[1:])))


def _record(dataset, env, episode, trajectory, pred):
    record = {"instr_id": episode["instr_id"], "scan": episode["scan"], "trajectory": trajectory,
              "submission": [[vp, 0.0, 0.0] for step in trajectory for vp in step], "decisions": len(trajectory) - 1,
              "forced_stop": False}
    if dataset.grounding:
        record["pred_obj_id"] = pred
    record.update(dataset.score(env, episode, record))  # what tagavlm eval stores
    return record


def _run(folder: Path, root: Path, name: str, records, dataset="reverie", split=SPLIT) -> Path:
    folder.mkdir(parents=True)
    run = {"agent": name, "split": split, "data_dir": str(root)}
    if dataset is not None:
        run["dataset"] = dataset
    (folder / "run.json").write_text(json.dumps(run))
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return folder


def _other_object(data, episode):
    """An object visible from the episode's last ground-truth viewpoint that is not the target (or None)."""
    objects = data.boxes.get(f"{episode['scan']}_{episode['path'][-1]}", {})
    return next((o for o, info in objects.items() if o != episode["obj_id"] and info["visible_pos"]), None)


@pytest.fixture(scope="module")
def runs(reverie, tmp_path_factory):
    """Three runs on the same episodes: ``oracle`` (ground-truth path, the target named), ``navigator``
    (the same path, another object or none named), ``stopper`` (stops at the start, names nothing)."""
    tmp = tmp_path_factory.mktemp("reverie_runs")
    dataset = get_dataset("reverie")
    env = SimpleNamespace(shortest_distances=reverie.connectivity.shortest_distances,
                          connectivity=reverie.connectivity)
    walk = {e["instr_id"]: [[vp] for vp in e["path"]] for e in reverie.episodes}
    oracle = [_record(dataset, env, e, walk[e["instr_id"]], e["obj_id"]) for e in reverie.episodes]
    navigator = [_record(dataset, env, e, walk[e["instr_id"]], _other_object(reverie, e) if k % 2 else None)
                 for k, e in enumerate(reverie.episodes)]
    stopper = [_record(dataset, env, e, [[e["path"][0]]], None) for e in reverie.episodes]
    return SimpleNamespace(
        tmp=tmp, oracle=_run(tmp / "oracle", reverie.root, "oracle", oracle),
        navigator=_run(tmp / "navigator", reverie.root, "navigator", navigator),
        stopper=_run(tmp / "stopper", reverie.root, "stopper", stopper), records=oracle, walk=walk)


def test_reverie_compare_table_and_paired_rgs_from_first_principles(reverie, runs):
    agents = [load_results(p, data_dir=reverie.root) for p in (runs.oracle, runs.navigator, runs.stopper)]
    assert {a.dataset for a in agents} == {"reverie"}
    [result] = compare(agents, resamples=500)
    assert result.dataset == "reverie" and result.episodes == EPISODES
    n = EPISODES
    lengths = [_length(reverie.connectivity, e["scan"], e["path"]) for e in reverie.episodes]
    start_seen = [e["path"][0] in reverie.goals[e["instr_id"]] for e in reverie.episodes]
    assert all(e["path"][-1] in reverie.goals[e["instr_id"]] for e in reverie.episodes)  # a gt path ends at a goal
    oracle, navigator, stopper = (result.rows[a] for a in ("oracle", "navigator", "stopper"))
    assert set(oracle) == {"TL", "OSR", "SR", "SPL", "RGS", "RGSPL", "episodes"}  # no NE / nDTW on REVERIE
    assert oracle == pytest.approx({"TL": sum(lengths) / n, "OSR": 100.0, "SR": 100.0, "SPL": 100.0, "RGS": 100.0,
                                    "RGSPL": 100.0, "episodes": n})
    assert navigator == pytest.approx({**oracle, "RGS": 0.0, "RGSPL": 0.0})
    stop_sr = 100.0 * sum(start_seen) / n
    stop_spl = 100.0 * sum(s and length == 0 for s, length in zip(start_seen, lengths)) / n
    assert stopper == pytest.approx({"TL": 0.0, "OSR": stop_sr, "SR": stop_sr, "SPL": stop_spl,
                                     "RGS": 0.0, "RGSPL": 0.0, "episodes": n})
    rgs = result.paired["navigator"]["RGS"]
    assert (rgs.diff, rgs.low, rgs.high) == (-100.0, -100.0, -100.0)
    assert result.paired["navigator"]["SR"].diff == 0.0 and result.mcnemar["navigator"].b == 0
    assert (result.mcnemar_rgs["navigator"].b, result.mcnemar_rgs["navigator"].c) == (n, 0)
    assert result.mcnemar_rgs["navigator"].p_value == pytest.approx(2.0 ** (1 - n))  # exact: 2 x (1/2)^n
    assert result.paired["stopper"]["SR"].diff == pytest.approx(stop_sr - 100.0)
    assert result.mcnemar["stopper"].b == n - sum(start_seen) and result.mcnemar["stopper"].c == 0
    text = to_markdown([result])
    assert text.startswith(f"### reverie {SPLIT}: {n} episodes, reference oracle\n")
    header = text.splitlines()[2]
    assert [cell.strip() for cell in header.strip("|").split("|")] == ["agent", "TL", "OSR", "SR", "SPL", "RGS",
                                                                        "RGSPL", "episodes"]
    stats_header = next(line for line in text.splitlines() if line.startswith("| agent") and "McNemar" in line)
    assert [cell.strip() for cell in stats_header.strip("|").split("|")] == [
        "agent", "ΔSR [95% CI]", "ΔSPL [95% CI]", "ΔRGS [95% CI]", "McNemar b/c", "p", "test", "RGS b/c", "p (RGS)"]
    assert "nDTW" not in text


def test_reverie_bootstrap_resamples_whole_paths(reverie, runs):
    """The resampling unit on REVERIE is the path_id (every object and instruction of a path together)."""
    from harness_adapters.analysis.compare import path_of

    ids = [e["instr_id"] for e in reverie.episodes]
    assert {path_of(i, "reverie") for i in ids} == {str(e["path_id"]) for e in reverie.episodes}
    assert path_of("4332_2") == "4332"  # R2R unchanged


def test_reverie_duet_and_leaderboard_files_score_like_our_run(reverie, runs, tmp_path):
    detail = tmp_path / f"detail_{SPLIT}.json"
    detail.write_text(json.dumps([{"instr_id": r["instr_id"], "trajectory": r["trajectory"],
                                   "pred_objid": int(r["pred_obj_id"]), "details": {}} for r in runs.records]))
    submit = tmp_path / f"submit_{SPLIT}.json"
    submit.write_text(json.dumps([{"instr_id": r["instr_id"], "trajectory": r["submission"],
                                   "predObjId": int(r["pred_obj_id"])} for r in runs.records]))
    none = tmp_path / "none" / f"submit_{SPLIT}.json"
    none.parent.mkdir()
    none.write_text(json.dumps([{"instr_id": r["instr_id"], "trajectory": r["submission"], "predObjId": -1}
                                for r in runs.records]))
    ours = load_results(runs.oracle, data_dir=reverie.root)
    others = [load_results(p, data_dir=reverie.root, dataset="reverie", name=name)
              for p, name in ((detail, "duet"), (submit, "leaderboard"), (none, "nothing"))]
    assert [a.kind for a in others] == ["duet", "submission", "submission"]
    [result] = compare([ours, *others], resamples=100)
    assert result.rows["duet"] == result.rows["oracle"] == result.rows["leaderboard"]
    assert result.rows["nothing"]["RGS"] == 0.0 and result.rows["nothing"]["SR"] == 100.0
    paths = write_outputs([result], tmp_path / "out", [ours, *others], 100, 0)
    saved = json.loads(paths["json"].read_text())
    assert saved["splits"][0]["dataset"] == "reverie" and saved["inputs"][1]["dataset"] == "reverie"
    assert set(saved["splits"][0]["paired"]["duet"]) == {"SR", "SPL", "RGS"}
    assert saved["splits"][0]["mcnemar_rgs"]["nothing"]["b"] == EPISODES


def _refusal(fn) -> str:
    with pytest.raises(ConfigError) as info:
        fn()
    message = str(info.value)
    assert "\n" not in message
    return message


def test_reverie_bad_input_is_refused_in_one_line(reverie, runs, tmp_path):
    root = reverie.root
    # a run of REVERIE read as another dataset
    assert "a run on reverie (its run.json says so), not on --dataset r2r" in _refusal(
        lambda: load_results(runs.oracle, data_dir=root, dataset="r2r"))
    assert "unknown dataset 'soon'" in _refusal(lambda: load_results(runs.oracle, data_dir=root, dataset="soon"))
    first = runs.records[0]
    # our record without / with a malformed predicted object
    for change, expected in ((lambda r: r.pop("pred_obj_id"), "no 'pred_obj_id'"),
                             (lambda r: r.update(pred_obj_id=7), "'pred_obj_id' must be an object id string")):
        record = json.loads(json.dumps(first))
        change(record)
        folder = _run(tmp_path / f"bad{len(list(tmp_path.iterdir()))}", root, "bad", [record])
        message = _refusal(lambda: load_results(folder, data_dir=root))
        assert expected in message and "line 1" in message and first["instr_id"] in message
    # a stored RGS that its prediction does not give
    forged = json.loads(json.dumps(first))
    forged["pred_obj_id"] = None
    folder = _run(tmp_path / "forged", root, "forged", [forged])
    assert "stored rgs 1.0 differs" in _refusal(lambda: load_results(folder, data_dir=root))
    # DUET entries: no pred_objid, a non-id
    for entry_change, expected in ((lambda e: e.pop("pred_objid"), "no 'pred_objid'"),
                                   (lambda e: e.update(pred_objid="lamp"), "'pred_objid' must be an object id")):
        entry = {"instr_id": first["instr_id"], "trajectory": first["trajectory"], "pred_objid": 3}
        entry_change(entry)
        path = tmp_path / f"d{len(list(tmp_path.iterdir()))}" / f"detail_{SPLIT}.json"
        path.parent.mkdir()
        path.write_text(json.dumps([entry]))
        assert expected in _refusal(lambda: load_results(path, data_dir=root, dataset="reverie"))
    # a leaderboard entry with a string predObjId (the REVERIE validator), a teleport (check_walk)
    bad = tmp_path / "s1" / f"submit_{SPLIT}.json"
    bad.parent.mkdir()
    bad.write_text(json.dumps([{"instr_id": first["instr_id"], "trajectory": first["submission"], "predObjId": "7"}]))
    assert "'predObjId' must be an object id" in _refusal(lambda: load_results(bad, data_dir=root, dataset="reverie"))
    episode = reverie.episodes[0]
    far = next(vp for vp in reverie.connectivity.graph(episode["scan"]).viewpoints
               if vp not in episode["path"] and not reverie.connectivity.graph(episode["scan"]).is_edge(
                   episode["path"][0], vp))
    teleport = tmp_path / "t" / f"detail_{SPLIT}.json"
    teleport.parent.mkdir()
    teleport.write_text(json.dumps([{"instr_id": episode["instr_id"], "trajectory": [[episode["path"][0]], [far]],
                                     "pred_objid": None}]))
    assert "is not an edge of the navigation graph" in _refusal(
        lambda: load_results(teleport, data_dir=root, dataset="reverie"))
    # an id of another split / dataset
    unknown = tmp_path / "u" / f"detail_{SPLIT}.json"
    unknown.parent.mkdir()
    unknown.write_text(json.dumps([{"instr_id": "4332_0", "trajectory": [[episode["path"][0]]], "pred_objid": None}]))
    assert "instr_id '4332_0' is not an episode of reverie val_unseen" in _refusal(
        lambda: load_results(unknown, data_dir=root, dataset="reverie"))


def test_reverie_compare_cli(reverie, runs, tmp_path):
    run = run_cli(["compare", runs.oracle, runs.navigator, "--resamples", "100", "--output", tmp_path / "cmp"])
    assert run.returncode == 0, run.stderr
    assert f"### reverie {SPLIT}: {EPISODES} episodes, reference oracle" in run.stdout
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 0
    run = run_cli(["compare", runs.oracle, "--dataset", "r4r"])
    assert run.returncode == 2
    assert run.stderr.startswith("tagavlm compare: error: ") and "not on --dataset r4r" in run.stderr
    assert run.stderr.count("\n") == 1


def test_reverie_plot_marks_the_target_objects_viewpoints(reverie, runs, tmp_path):
    maps = episode_maps_from_results(runs.oracle / "results.jsonl", reverie.root, episodes=3)
    for episode_map, episode in zip(maps, reverie.episodes):
        assert list(episode_map.goal_viewpoints) == reverie.goals[episode["instr_id"]]
        assert episode_map.target_object == episode["obj_id"] and episode_map.pred_obj_id == episode["obj_id"]
        assert episode_map.metrics == {"SR": 1.0, "OSR": 1.0, "SPL": 1.0, "RGS": 1.0}
        assert episode_map.instruction == episode["instruction"]
    fig = draw_episode_map(maps[0])
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    views = [v for v in maps[0].goal_viewpoints if v in maps[0].positions]
    assert f"sees object {maps[0].target_object} ({len(views)} viewpoint{'s' if len(views) != 1 else ''})" in labels
    assert "ground-truth end" in labels and not any("m circle" in label for label in labels)
    run = run_cli(["plot", "--results", runs.oracle / "results.jsonl", "--data-dir", reverie.root,
                   "--output", tmp_path / "maps", "--episodes", "1", "--no-progress"])
    assert run.returncode == 0, run.stderr
    png = tmp_path / "maps" / f"{reverie.episodes[0]['instr_id']}.png"
    from PIL import Image

    pixels = np.asarray(Image.open(png).convert("RGB")).astype(int)
    target = np.array([int(COLOURS["target_views"][i:i + 2], 16) for i in (1, 3, 5)])
    assert (np.abs(pixels - target).max(axis=-1) <= 12).any()  # the target's viewpoints are drawn
    run = run_cli(["plot", "--results", runs.oracle / "results.jsonl", "--data-dir", reverie.root,
                   "--output", tmp_path / "maps2", "--dataset", "r2r"])
    assert run.returncode == 2 and "not on --dataset r2r" in run.stderr and run.stderr.count("\n") == 1


def test_reverie_outcomes_count_grounding(reverie, runs, tmp_path):
    oracle = episode_outcomes(runs.oracle / "results.jsonl", reverie.root)
    navigator = episode_outcomes(runs.navigator / "results.jsonl", reverie.root)
    stopper = episode_outcomes(runs.stopper / "results.jsonl", reverie.root)
    n = EPISODES
    assert (oracle.success, oracle.grounded, oracle.no_object, oracle.success_not_grounded) == (n, n, 0, 0)
    named = sum(1 for k, e in enumerate(reverie.episodes) if k % 2 and _other_object(reverie, e) is not None)
    assert (navigator.success, navigator.grounded, navigator.no_object, navigator.success_not_grounded) == (
        n, 0, n - named, n)
    assert stopper.grounded == 0 and stopper.no_object == n and stopper.stopped_without_moving == n
    table = markdown([("oracle", oracle), ("navigator", navigator)])
    assert "| named the target object (RGS) | episodes | 100.0 (24) | 0.0 (0) |" in table
    assert "| successes that named another object or none | successes | 0.0 (0) | 100.0 (24) |" in table
    assert oracle.to_json()["counts"]["grounded"] == n
    assert "| failures that passed a viewpoint that sees the target | failures |" in table
    assert "success radius" not in table
    run = run_cli(["outcomes", "--results", runs.navigator / "results.jsonl", "--data-dir", reverie.root])
    assert run.returncode == 0 and "named no object" in run.stdout
    record = json.loads((runs.oracle / "results.jsonl").read_text().splitlines()[0])
    record.pop("pred_obj_id")
    bare = _run(tmp_path / "bare", reverie.root, "bare", [record])
    run = run_cli(["outcomes", "--results", bare / "results.jsonl", "--data-dir", reverie.root])
    assert run.returncode == 2 and f"episode {record['instr_id']} has no 'pred_obj_id'" in run.stderr
    assert run.stderr.count("\n") == 1


# --------------------------------------------------------------------------- R4R
@pytest.fixture(scope="module")
def r4r(data_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("r4r_data")
    for name in ("r2r", "connectivity"):
        (root / name).symlink_to(Path(data_dir, name).resolve(), target_is_directory=True)
    write_r4r(make_r4r(root, "val_seen"), root / "r4r" / "R4R_val_seen.json")
    connectivity = Connectivity(root)
    dataset = get_dataset("r4r")
    episodes = dataset.load(root, "val_seen", connectivity)[:12]
    env = SimpleNamespace(shortest_distances=connectivity.shortest_distances, connectivity=connectivity)
    walker = [_record(dataset, env, e, [[vp] for vp in e["path"]], None) for e in episodes]
    # the shortest path from start to goal: successful, off the reference path where that is not the shortest
    shortest = [_record(dataset, env, e, [[vp] for vp in connectivity.shortest_paths[e["scan"]][e["path"][0]][
        e["path"][-1]]], None) for e in episodes]
    runs = tmp_path_factory.mktemp("r4r_runs")
    return SimpleNamespace(root=root, episodes=episodes, connectivity=connectivity,
                           walker=_run(runs / "walker", root, "walker", walker, dataset="r4r", split="val_seen"),
                           shortest=_run(runs / "shortest", root, "shortest", shortest, dataset="r4r",
                                         split="val_seen"))


def test_r4r_compare_plot_and_outcomes(r4r, tmp_path):
    agents = [load_results(p, data_dir=r4r.root) for p in (r4r.walker, r4r.shortest)]
    [result] = compare(agents, resamples=200)
    assert result.dataset == "r4r"
    lengths = [_length(r4r.connectivity, e["scan"], e["path"]) for e in r4r.episodes]
    walker = result.rows["walker"]
    assert list(walker) == ["TL", "NE", "OSR", "SR", "SPL", "nDTW", "SDTW", "CLS", "episodes"]
    assert walker == pytest.approx({"TL": float(np.mean(lengths)), "NE": 0.0, "OSR": 100.0, "SR": 100.0,
                                    "SPL": 100.0, "nDTW": 100.0, "SDTW": 100.0, "CLS": 100.0, "episodes": 12})
    shortest = result.rows["shortest"]
    assert shortest["SR"] == 100.0 and shortest["NE"] == 0.0
    # R4R's joined paths are longer than the shortest ones: path fidelity tells the two agents apart
    detour = [not math.isclose(length, r4r.connectivity.graph(e["scan"]).shortest_distances[e["path"][0]][
        e["path"][-1]]) for e, length in zip(r4r.episodes, lengths)]
    assert any(detour) and shortest["nDTW"] < 100.0 and shortest["CLS"] < 100.0
    text = to_markdown([result])
    assert text.startswith("### r4r val_seen: 12 episodes, reference walker\n") and "ΔRGS" not in text
    maps = episode_maps_from_results(r4r.walker / "results.jsonl", r4r.root, episodes=2)
    assert [m.instr_id for m in maps] == [e["instr_id"] for e in r4r.episodes[:2]]
    assert maps[0].goal_viewpoints == () and maps[0].metrics["nDTW"] == pytest.approx(1.0)
    labels = [t.get_text() for t in draw_episode_map(maps[0]).axes[0].get_legend().get_texts()]
    assert any("m circle" in label for label in labels)  # R4R's goal is a viewpoint with a radius, as R2R's
    report = episode_outcomes(r4r.shortest / "results.jsonl", r4r.root)
    assert report.success == 12 and report.grounded is None and "grounded" not in report.to_json()["counts"]
    run = run_cli(["outcomes", "--results", r4r.walker / "results.jsonl", "--data-dir", r4r.root,
                   "--dataset", "reverie"])
    assert run.returncode == 2 and "a run on r4r (its run.json says so), not on --dataset reverie" in run.stderr
