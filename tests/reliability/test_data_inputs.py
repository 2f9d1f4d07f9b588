"""Bad annotations, connectivity, results files and output folders: each one a clean refusal.

Every case goes through the real ``tagavlm`` command line (:func:`tests.reliability.fuzzing.expect_refusal`:
exit 2, an ``error:`` line naming the file or field, no traceback, no protected file changed). The
structured mutations are drawn by ``hypothesis`` with a fixed profile (``derandomize=True``), so a
CI run tries the same inputs every time.
"""
from __future__ import annotations

import json
import shutil
import tempfile
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from harness_adapters.builtin.baselines import ShortestAgent
from harness_adapters.builtin.connectivity import AsymmetricConnectivityWarning, Connectivity, load_scan_graph
from harness_adapters.builtin.episodes import MAX_PROBLEMS_SHOWN
from harness_adapters.builtin.metrics import episode_metrics, official_episode_metrics
from harness_adapters.builtin.run_folder import LOCK_FILENAME, RunFolderError, open_run_folder
from harness_adapters.builtin.sap_builder import SapBuildConfig, augmentation_source, build_sap
from tagavlm_plugin.agent_api import Episode
from tests.adapters.builtin_world import write_world
from tests.reliability.fuzzing import expect_refusal, run_cli

SPLIT = "val_tiny"
ANNOTATIONS = f"R2R_{SPLIT}.json"
GRID_FILE = "grid_connectivity.json"
FUZZ = settings(max_examples=12, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
"""The fixed hypothesis profile of this module (same inputs on every run, a few seconds)."""


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return write_world(tmp_path_factory.mktemp("pristine") / "data", n_paths=6)


def _copy_world(pristine: Path) -> Path:
    root = Path(tempfile.mkdtemp(prefix="h3_world_")) / "data"
    shutil.copytree(pristine, root)
    return root


@pytest.fixture()
def world(pristine) -> Path:
    root = _copy_world(pristine)
    yield root
    shutil.rmtree(root.parent, ignore_errors=True)


def _items(world: Path, split: str = SPLIT) -> list:
    return json.loads((world / "r2r" / f"R2R_{split}.json").read_text())


def _write_items(world: Path, items: object, split: str = SPLIT) -> None:
    (world / "r2r" / f"R2R_{split}.json").write_text(json.dumps(items))


def _eval_argv(world: Path, out: Path, *extra: str, agent: str = "random", split: str = SPLIT) -> list[str]:
    return ["eval", "--agent", agent, "--split", split, "--data-dir", str(world), "--output", str(out),
            "--no-progress", *extra]


# --------------------------------------------------------------------------- annotations
BAD_ITEM_VALUES = {
    "instructions": ["walk to the door", [], [""], [3], [None], {"a": 1}],
    "path": ["g00", [], [3], ["g00", "../../etc"], None],
    "heading": ["north", None, float("nan"), True],
    "scan": ["../../x", 3, "grid/../grid", ""],
    "path_id": [None, [1], "a/b", True],
    "distance": ["far", -1.0, float("inf")],
}


@FUZZ
@given(data=st.data())
def test_fuzzed_annotation_item_is_refused_naming_file_entry_and_field(pristine, data):
    world = _copy_world(pristine)
    try:
        items = _items(world)
        n = data.draw(st.integers(0, len(items) - 1), label="item")
        field = data.draw(st.sampled_from(sorted(BAD_ITEM_VALUES)), label="field")
        value = data.draw(st.sampled_from(BAD_ITEM_VALUES[field]), label="value")
        items[n][field] = value
        _write_items(world, items)
        entry = f"item #{n}" if field == "path_id" else f"path_id {items[n]['path_id']}"
        expect_refusal(_eval_argv(world, world.parent / "out"), names=[ANNOTATIONS, entry, f"'{field}'"],
                       protect=[world])
        assert not (world.parent / "out").exists()  # refused before the output folder was made
    finally:
        shutil.rmtree(world.parent, ignore_errors=True)


@FUZZ
@given(drop=st.sets(st.sampled_from(["scan", "path_id", "path", "heading", "instructions"]), min_size=1),
       shape=st.sampled_from(["list", "string", "number", "null"]))
def test_missing_keys_and_non_object_items_are_named(pristine, drop, shape):
    world = _copy_world(pristine)
    try:
        items = _items(world)
        for key in drop:
            del items[1][key]
        items[2] = {"list": ["grid"], "string": "grid", "number": 4, "null": None}[shape]
        _write_items(world, items)
        names = [ANNOTATIONS, "2 problems", "item #1 has no", "item #2 is a"] + [repr(k) for k in drop]
        expect_refusal(_eval_argv(world, world.parent / "out"), names=names, protect=[world])
    finally:
        shutil.rmtree(world.parent, ignore_errors=True)


def test_every_problem_is_reported_at_once(world, tmp_path):
    items = _items(world)
    bad = MAX_PROBLEMS_SHOWN + 5
    items = [dict(items[k % len(items)], path_id=500 + k, instructions="one string") for k in range(bad)]
    _write_items(world, items)
    err = expect_refusal(_eval_argv(world, tmp_path / "out"), names=[ANNOTATIONS, f"{bad} problems", "... and 5 more"],
                         protect=[world])
    assert err.count("'instructions' must be a non-empty list") == MAX_PROBLEMS_SHOWN
    assert len([line for line in err.splitlines() if line.strip()]) == 1  # one line


def test_duplicate_path_id_and_one_node_ground_truth(world, tmp_path):
    items = _items(world)
    items[3]["path_id"] = items[1]["path_id"]
    items[4]["path"] = items[4]["path"][:1]
    _write_items(world, items)
    expect_refusal(_eval_argv(world, tmp_path / "out"),
                   names=[ANNOTATIONS, f"item #3: 'path_id' {items[1]['path_id']} repeats item #1",
                          f"path_id {items[4]['path_id']}: 'path' has only the start"], protect=[world])


def test_empty_split_is_refused(world, tmp_path):
    _write_items(world, [])
    expect_refusal(_eval_argv(world, tmp_path / "out"), names=[ANNOTATIONS, "holds no paths"], protect=[world])


def test_non_walk_ground_truth_refused_unless_allowed(world, tmp_path, capsys):
    items = _items(world)
    items[0]["path"] = ["g00", "g02"]  # skips g01: not an edge of the grid
    _write_items(world, items)
    expect_refusal(_eval_argv(world, tmp_path / "out"),
                   names=[ANNOTATIONS, "path_id 0", "'path' step 0 g00 -> g02 is not an edge", "--allow-non-walk-gt"],
                   protect=[world])
    run = run_cli(_eval_argv(world, tmp_path / "allowed", "--allow-non-walk-gt", agent="shortest"))
    assert run.returncode == 0, run.stderr
    record = json.loads((tmp_path / "allowed" / "results.jsonl").read_text().splitlines()[0])
    assert record["metrics"]["success"] == 1.0  # scored against the goal g02


def _isolate(world: Path, viewpoint: str) -> None:
    """Cut every edge of ``viewpoint`` in the grid's connectivity (both directions)."""
    path = world / "connectivity" / GRID_FILE
    items = json.loads(path.read_text())
    names = [item["image_id"] for item in items]
    k = names.index(viewpoint)
    for item in items:
        item["unobstructed"][k] = False
    items[k]["unobstructed"] = [False] * len(items)
    path.write_text(json.dumps(items))


def test_unreachable_goal_is_an_error_not_a_keyerror(world, tmp_path):
    _isolate(world, "g33")
    items = _items(world)
    items[0]["path"] = ["g00", "g33"]
    _write_items(world, items)
    expect_refusal(_eval_argv(world, tmp_path / "out", "--allow-non-walk-gt"),
                   names=[ANNOTATIONS, "path_id 0", "goal g33 is not reachable from the start g00"], protect=[world])
    graph = load_scan_graph(world, "grid")
    with pytest.raises(ValueError, match="'g00' is not reachable from the goal 'g33'"):
        episode_metrics(graph.shortest_distances, [["g00"]], ["g00", "g33"])
    with pytest.raises(ValueError, match="not reachable from the goal 'g33'"):
        official_episode_metrics(graph.shortest_distances, graph.is_edge, [["g00", 0.0, 0.0]], ["g00", "g33"])
    agent = ShortestAgent(Connectivity(world).shortest_paths)
    agent.reset_batch([Episode("0_0", "grid", "g00", 0.0, "go")])
    with pytest.raises(ValueError, match="goal g33 is not reachable from g00"):
        agent.act_batch([{"instr_id": "0_0", "scan": "grid", "viewpoint": "g00", "gt_path": ["g00", "g33"]}])


def test_start_with_no_neighbours_on_test_split_runs(world, tmp_path):
    _isolate(world, "g33")
    items = _items(world, "test_tiny")
    items[0]["path"] = ["g33"]
    _write_items(world, items, "test_tiny")
    run = run_cli(_eval_argv(world, tmp_path / "out", split="test_tiny"))
    assert run.returncode == 0, run.stderr
    first = json.loads((tmp_path / "out" / "results.jsonl").read_text().splitlines()[0])
    assert first["trajectory"] == [["g33"]]


def test_agent_that_needs_ground_truth_on_test_split(world, tmp_path):
    expect_refusal(_eval_argv(world, tmp_path / "out", agent="shortest", split="test_tiny"),
                   names=["'shortest' needs the ground truth", "test_tiny"], protect=[world])
    assert not (tmp_path / "out").exists()  # the folder it created for the run is gone again


# --------------------------------------------------------------------------- path traversal
def test_scan_ids_that_would_leave_the_data_dir(world, tmp_path):
    scans = world / "connectivity" / "scans.txt"
    scans.write_text("star\ngrid\n../../x\n")
    expect_refusal(_eval_argv(world, tmp_path / "out"), names=["scans.txt", "line 3", "'../../x'"], protect=[world])
    scans.write_text("star\ngrid\n")
    items = _items(world)
    items[2]["scan"] = "../../x"
    _write_items(world, items)
    expect_refusal(_eval_argv(world, tmp_path / "out"), names=[ANNOTATIONS, "path_id 2", "'scan'"], protect=[world])
    with pytest.raises(ValueError, match=r"scan id '\.\./x' is not of the form"):
        Connectivity(world).graph("../x")


def test_build_sap_aug_connectivity_traversal(world, tmp_path):
    items = _items(world)
    items[1]["scan"] = "../../../etc/passwd"
    aug = tmp_path / "aug.json"
    aug.write_text(json.dumps(items))
    with pytest.raises(ValueError, match=r"aug\.json: path_id 1: 'scan' must be a scan id"):
        build_sap(SapBuildConfig(sources=(augmentation_source(aug, world, "aug"),)), tmp_path / "sap")
    assert not (tmp_path / "sap").exists()


# --------------------------------------------------------------------------- connectivity
BAD_VIEWPOINT_VALUES = {
    "pose": ["pose", None, [1.0] * 12, [1.0] * 17, [1.0] * 15 + ["x"], [1.0] * 15 + [float("nan")], {"x": 1}],
    "image_id": [3, "../g", "", None],
    "included": ["yes", 1, None],
    "unobstructed": ["all", [True], None],
}


@FUZZ
@given(data=st.data())
def test_fuzzed_connectivity_entry_is_refused_naming_the_file(pristine, data):
    world = _copy_world(pristine)
    try:
        path = world / "connectivity" / GRID_FILE
        items = json.loads(path.read_text())
        k = data.draw(st.integers(0, len(items) - 1), label="viewpoint")
        field = data.draw(st.sampled_from(sorted(BAD_VIEWPOINT_VALUES)), label="field")
        value = data.draw(st.sampled_from(BAD_VIEWPOINT_VALUES[field]), label="value")
        drop = data.draw(st.booleans(), label="drop the key instead")
        if drop:
            del items[k][field]
        else:
            items[k][field] = value
        path.write_text(json.dumps(items))
        expect_refusal(_eval_argv(world, world.parent / "out"), names=[GRID_FILE, repr(field) if drop else field],
                       protect=[world])
    finally:
        shutil.rmtree(world.parent, ignore_errors=True)


def test_asymmetric_unobstructed_keeps_duet_edges_and_warns_once(world):
    path = world / "connectivity" / GRID_FILE
    items = json.loads(path.read_text())
    names = [item["image_id"] for item in items]
    a, b, c = names.index("g00"), names.index("g01"), names.index("g10")
    items[a]["unobstructed"][b] = False  # g01 still sees g00: one-sided
    items[c]["unobstructed"][a] = False  # g00 still sees g10: one-sided
    path.write_text(json.dumps(items))
    with pytest.warns(AsymmetricConnectivityWarning, match=r"grid_connectivity.json: 'unobstructed' is not symmetric "
                                                           r"for 2 viewpoint pair"):
        graph = load_scan_graph(world, "grid")
    assert graph.is_edge("g00", "g01") and graph.is_edge("g00", "g10")  # DUET: an edge when either side is open
    with warnings.catch_warnings():
        warnings.simplefilter("error", AsymmetricConnectivityWarning)
        load_scan_graph(world, "grid")  # once per file


def test_real_connectivity_is_valid_and_symmetric(data_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("error", AsymmetricConnectivityWarning)
        conn = Connectivity(data_dir)
        for scan in conn.scans:
            conn.graph(scan)
    assert len(conn.scans) == 90


# --------------------------------------------------------------------------- results files
@FUZZ
@given(data=st.data())
def test_corrupt_result_lines_are_moved_aside_and_rerun(pristine, data):
    world = _copy_world(pristine)
    try:
        reference = world.parent / "reference"
        assert run_cli(_eval_argv(world, reference)).returncode == 0
        complete = (reference / "results.jsonl").read_text().splitlines(keepends=True)
        out = world.parent / "out"
        shutil.copytree(reference, out)
        lines = list(complete)
        picks = data.draw(st.sets(st.integers(0, len(lines) - 2), min_size=1, max_size=3), label="lines")
        for k in picks:
            how = data.draw(st.sampled_from(["garbage", "cut", "array", "no_id", "no_metrics", "bytes"]), label="how")
            record = json.loads(lines[k])
            lines[k] = {
                "garbage": "}{ not json\n", "cut": lines[k][: len(lines[k]) // 2] + "\n", "array": "[1, 2]\n",
                "no_id": json.dumps({k2: v for k2, v in record.items() if k2 != "instr_id"}) + "\n",
                "no_metrics": json.dumps({k2: v for k2, v in record.items() if k2 != "metrics"}) + "\n",
                "bytes": "\udcff\n",
            }[how]
        (out / "results.jsonl").write_bytes("".join(lines).encode("utf-8", "surrogateescape"))
        run = run_cli(_eval_argv(world, out))
        assert run.returncode == 0, run.stderr
        assert f"moved {len(picks)} corrupt line(s)" in run.stderr and "results.rejected.jsonl" in run.stderr
        assert (out / "results.jsonl").read_text() == "".join(complete)
        assert len((out / "results.rejected.jsonl").read_bytes().splitlines()) == len(picks)
        for name in ("metrics.json", f"submit_{SPLIT}.json"):
            assert (out / name).read_bytes() == (reference / name).read_bytes()
    finally:
        shutil.rmtree(world.parent, ignore_errors=True)


def test_results_of_another_run_and_bad_run_json(world, tmp_path):
    out = tmp_path / "out"
    assert run_cli(_eval_argv(world, out)).returncode == 0
    with (out / "results.jsonl").open("a") as fh:
        fh.write(json.dumps({"instr_id": "999_0", "trajectory": [], "submission": []}) + "\n")
    expect_refusal(_eval_argv(world, out), names=["results.jsonl", "'999_0'"], protect=[world])
    (out / "run.json").write_text("{not json")
    expect_refusal(_eval_argv(world, out), names=["run.json", "not valid JSON"], protect=[world, out])


def test_same_ids_other_data_is_refused_naming_the_field(world, tmp_path):
    out = tmp_path / "out"
    assert run_cli(_eval_argv(world, out)).returncode == 0
    copy = tmp_path / "copy" / "data"
    shutil.copytree(world, copy)
    assert run_cli(_eval_argv(copy, out)).returncode == 0  # the same data elsewhere: the same run, resumed
    items = _items(copy)
    items[0]["path"] = list(reversed(items[0]["path"]))  # same ids, another goal
    _write_items(copy, items)
    expect_refusal(_eval_argv(copy, out), names=["fingerprint.annotations_sha256"], protect=[out, copy])
    _write_items(copy, _items(world))
    conn = copy / "connectivity" / GRID_FILE
    conn.write_text(conn.read_text().replace('"height": 1.5', '"height": 1.6'))
    expect_refusal(_eval_argv(copy, out), names=["fingerprint.connectivity_sha256"], protect=[out, copy])
    expect_refusal(_eval_argv(world, out, "--set", "max_episodes=5"), names=["fingerprint.max_episodes"],
                   protect=[out])


def test_agent_option_files_enter_the_fingerprint(world, tmp_path):
    from harness_adapters.builtin.evaluate import EvalConfig, data_fingerprint

    store = tmp_path / "store"
    store.mkdir()
    (store / "a.json").write_text("1")
    cfg = EvalConfig(agent_options={"image_store": {"path": str(store)}, "device": "cpu"})
    ann = world / "r2r" / ANNOTATIONS
    first = data_fingerprint(cfg, ann, [], [])["agent_files"]
    assert list(first) == ["agent_options.image_store.path"]
    (store / "a.json").write_text("2")
    assert data_fingerprint(cfg, ann, [], [])["agent_files"] != first


# --------------------------------------------------------------------------- output folders
def test_output_folder_refusals(world, tmp_path, monkeypatch):
    expect_refusal(_eval_argv(world, tmp_path / "x", "--set", "output="), names=["output: empty"], protect=[world])
    unrelated = tmp_path / "checkpoint"
    unrelated.mkdir()
    (unrelated / "model.safetensors").write_bytes(b"weights")
    expect_refusal(_eval_argv(world, unrelated), names=[str(unrelated), "not empty", "model.safetensors"],
                   protect=[unrelated])
    afile = tmp_path / "afile"
    afile.write_text("x")
    expect_refusal(_eval_argv(world, afile), names=[str(afile), "not a folder"], protect=[afile])
    expect_refusal(_eval_argv(world, afile / "sub"), names=[str(afile / "sub"), "cannot create folder"],
                   protect=[afile])
    readonly = tmp_path / "readonly"
    readonly.mkdir()
    import harness_adapters.builtin.run_folder as run_folder

    monkeypatch.setattr(run_folder.os, "access", lambda path, mode: Path(path) != readonly)
    expect_refusal(_eval_argv(world, readonly), names=[str(readonly), "permission denied"], protect=[readonly])


def test_build_sap_folder_refusals(world, tmp_path):
    source = (augmentation_source(world / "r2r" / ANNOTATIONS, world, "tiny"),)
    eval_out = tmp_path / "eval_out"
    assert run_cli(_eval_argv(world, eval_out)).returncode == 0
    with pytest.raises(RunFolderError, match="is not empty and is not a tagavlm build-sap folder"):
        build_sap(SapBuildConfig(sources=source), eval_out)
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(RunFolderError, match="exists and is not a folder"):
        build_sap(SapBuildConfig(sources=source), afile)
    with pytest.raises(RunFolderError, match="cannot create folder"):
        build_sap(SapBuildConfig(sources=source), afile / "sub")


def test_run_folder_lock_is_exclusive_and_leaves_no_trace(tmp_path):
    folder = tmp_path / "run"
    with open_run_folder(folder, "train", ("config.yaml",)) as held:
        assert held.locked
        info = json.loads((folder / LOCK_FILENAME).read_text())
        assert info["kind"] == "train"
        with pytest.raises(RunFolderError, match=rf"in use by another tagavlm process \(PID {info['pid']}\)"):
            open_run_folder(folder, "train")
        with pytest.raises(RunFolderError, match="is a tagavlm train folder, not a demo one"):
            open_run_folder(folder, "demo", ("runs",))
    assert not folder.exists()  # created by a run that wrote nothing: removed on release
    folder.mkdir()
    (folder / "config.yaml").write_text("x")
    with open_run_folder(folder, "train", ("config.yaml",)):
        pass
    assert (folder / LOCK_FILENAME).read_bytes() == b""  # released cleanly: the lock file is empty again


# --------------------------------------------------------------------------- plots of a test split
def test_plot_of_a_test_split_draws_no_goal(world, tmp_path):
    pytest.importorskip("matplotlib")
    import numpy as np
    from PIL import Image

    from harness_adapters.analysis.plotting import COLOURS, plot_results

    out = tmp_path / "run"
    assert run_cli(_eval_argv(world, out, split="test_tiny")).returncode == 0
    assert run_cli(_eval_argv(world, tmp_path / "val")).returncode == 0
    pngs = {split: plot_results(folder / "results.jsonl", world, tmp_path / f"maps_{split}", episodes=1, split=split)
            for split, folder in (("test_tiny", out), (SPLIT, tmp_path / "val"))}
    goal = np.array([int(COLOURS["goal"][i:i + 2], 16) for i in (1, 3, 5)], dtype=np.int16)

    def has_goal(path: Path) -> bool:
        with Image.open(path) as img:
            pixels = np.asarray(img.convert("RGB"), dtype=np.int16)
        return bool((np.abs(pixels - goal).max(axis=-1) <= 12).any())

    assert has_goal(pngs[SPLIT][0]) and not has_goal(pngs["test_tiny"][0])


def test_train_output_dir_refusals(tmp_path):
    """``tagavlm train`` checks ``checkpoint.output_dir`` like every run folder (before any model is built)."""
    config = Path(__file__).resolve().parents[2] / "eval_configs" / "train_stage2_r2r.yaml"
    afile = tmp_path / "afile"
    afile.write_text("x")
    unrelated = tmp_path / "unrelated"
    unrelated.mkdir()
    (unrelated / "notes.txt").write_text("mine")
    for target, message in ((afile, "exists and is not a folder"), (afile / "sub", "cannot create folder"),
                            (unrelated, "is not empty and is not a tagavlm train folder"), ("", "empty")):
        run = run_cli(["train", "--config", str(config), "--set", "validation.every_steps=0",
                       "--set", f"checkpoint.output_dir={target}"])
        assert run.returncode == 2 and "checkpoint.output_dir: " in run.stderr and str(target) in run.stderr, run.stderr
        assert message in run.stderr and "Traceback" not in run.stderr
    assert sorted(p.name for p in unrelated.iterdir()) == ["notes.txt"]  # nothing written next to it


def test_demo_output_dir_is_checked_before_any_work(tmp_path):
    """``tagavlm demo`` checks and locks its ``output_dir`` before it builds a world or trains anything."""
    from harness_adapters.demo.pipeline import load_demo_config, run_demo

    afile = tmp_path / "afile"
    afile.write_text("x")
    unrelated = tmp_path / "photos"
    unrelated.mkdir()
    (unrelated / "cat.jpg").write_bytes(b"jpg")
    for target, message in ((afile, "exists and is not a folder"), (unrelated, "not a tagavlm demo folder")):
        cfg = load_demo_config(None, [], cache_dir=tmp_path / "cache", output_dir=target)
        with pytest.raises(RunFolderError, match=f"output_dir: .*{message}"):
            run_demo(cfg, log=lambda message: None)
    assert not (tmp_path / "cache").exists()  # refused before the world was built


# --------------------------------------------------------------------------- bytes that are not text
NOT_UTF8 = b"\xff\xfe\x00 not text \x80"


@pytest.mark.parametrize("name", ["annotations", "scans.txt", "connectivity"])
def test_data_files_that_are_not_utf8_are_named(world, tmp_path, name):
    target = {"annotations": world / "r2r" / ANNOTATIONS, "scans.txt": world / "connectivity" / "scans.txt",
              "connectivity": world / "connectivity" / GRID_FILE}[name]
    target.write_bytes(NOT_UTF8)
    expect_refusal(_eval_argv(world, tmp_path / "out"), names=[target.name, "not UTF-8"], protect=[world])


def test_results_and_annotations_that_are_not_utf8_are_named_by_plot(world, tmp_path):
    out = tmp_path / "run"
    assert run_cli(_eval_argv(world, out)).returncode == 0
    results = out / "results.jsonl"
    good = results.read_bytes()
    results.write_bytes(NOT_UTF8)
    plot = ["plot", "--results", str(results), "--data-dir", str(world), "--output", str(tmp_path / "maps"),
            "--no-progress"]
    expect_refusal(plot, names=["results.jsonl", "not UTF-8"], protect=[world, out])
    results.write_bytes(good)
    (world / "r2r" / ANNOTATIONS).write_bytes(NOT_UTF8)
    expect_refusal(plot, names=[ANNOTATIONS, "not UTF-8"], protect=[world, out])
