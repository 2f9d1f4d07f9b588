"""Bad input, round 3 (issue 27), the silently-wrong class: inputs that used to exit 0 with a wrong
result, or write outside the output folder, are each one clean one-line refusal (or a correct result).

- render-views: every id that becomes a path (``--scans``, connectivity ``image_id``s, ``--viewpoints``)
  goes through the eval path's safe-id check; nothing is written anywhere.
- compare: each of the four readers (our runs, DUET files, MapGPT cases, leaderboard submissions)
  validates trajectories as the official R2R evaluation (start = the episode's start, every hop an
  edge); runs are rescored from their trajectories and an edited metric is refused; duplicate ids,
  non-string ids and non-finite metrics are refused naming the file and the id.
- sharded eval: a rank file carries its run's identity; a foreign, header-less or edited rank file is
  refused when folded, a genuine one folds into the bytes of an uninterrupted run.
- connectivity: a duplicated ``image_id`` is refused naming the file and the id; a heading that
  passes ``isfinite`` but not ``snap_heading`` (1e308) is refused before the run.

Cases are generated here (hypothesis with the fixed profile, plus hand-picked worst cases); each
refusal is checked by :func:`tests.reliability.round3.refuse` (exit 2, one ``error:`` line, no
traceback, protected files unchanged).
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from harness_adapters.analysis.compare import _markdown
from harness_adapters.builtin.connectivity import is_safe_id
from harness_adapters.builtin.evaluate import IDENTITY_FIELDS, rank_file_header
from tests.adapters.builtin_world import write_world
from tests.adapters.test_render_views import SCAN, SIZE, _make_data
from tests.reliability.fuzzing import run_cli
from tests.reliability.hypothesis_profile import fuzz_settings
from tests.reliability.round3 import files_under, records, refuse, write_records

SPLIT = "val_tiny"
TRAVERSAL_IDS = ("../../../x", "..", "../x", "a/b", "/tmp/x", "./a", "x/../../y", "~", "a\\b", "a b", "")
UNSAFE_IDS = st.text(min_size=1, max_size=12).filter(lambda t: not is_safe_id(t) and "\x00" not in t)


# --------------------------------------------------------------------------- render-views: path traversal
@pytest.fixture()
def render_data(tmp_path):
    skyboxes, data, items = _make_data(tmp_path / "in", 2)
    return tmp_path, skyboxes, data, items


def _render(skyboxes: Path, data: Path, out: Path, *extra: str) -> list[str]:
    return ["render-views", "--skyboxes", skyboxes, "--data-dir", data, "--output", out, "--size", SIZE,
            "--no-progress", *extra]


@pytest.mark.parametrize("layout", ["folder", "out.h5"])
@pytest.mark.parametrize("bad", TRAVERSAL_IDS[:4])
def test_render_views_refuses_a_connectivity_image_id_that_is_a_path(render_data, layout, bad):
    root, skyboxes, data, items = render_data
    conn = data / "connectivity" / f"{SCAN}_connectivity.json"
    rows = json.loads(conn.read_text())
    rows[1]["image_id"] = bad
    conn.write_text(json.dumps(rows))
    out = root / "deep" / "er" / layout
    before = files_under(root)
    refuse(_render(skyboxes, data, out, "--viewpoints", items[0]["image_id"]), names=[conn.name, "viewpoint #1"],
           protect=[root])
    refuse(_render(skyboxes, data, out), names=[conn.name, repr(bad)], protect=[root])
    assert files_under(root) == before and not out.exists()


@fuzz_settings(8)
@given(bad=st.one_of(st.sampled_from(TRAVERSAL_IDS), UNSAFE_IDS), flag=st.sampled_from(["--scans", "--viewpoints"]))
def test_render_views_refuses_unsafe_scans_and_viewpoints_flags(tmp_path_factory, bad, flag):
    root = tmp_path_factory.mktemp("rv")
    skyboxes, data, _ = _make_data(root / "in", 1)
    before = files_under(root)
    refuse(_render(skyboxes, data, root / "out", flag, bad), names=[flag], protect=[root])
    assert files_under(root) == before


def test_downsize_skybox_refuses_an_unsafe_scan(tmp_path):
    skyboxes, _, _ = _make_data(tmp_path / "in", 1)
    for bad in TRAVERSAL_IDS[:5]:
        refuse(["downsize-skybox", "--skyboxes", skyboxes, "--scans", bad, "--no-progress"], names=["--scans"],
               protect=[tmp_path])


def test_render_views_refuses_a_duplicated_image_id(render_data):
    root, skyboxes, data, items = render_data
    conn = data / "connectivity" / f"{SCAN}_connectivity.json"
    rows = json.loads(conn.read_text())
    rows[1]["image_id"] = rows[0]["image_id"]
    conn.write_text(json.dumps(rows))
    refuse(_render(skyboxes, data, root / "out"), names=[conn.name, rows[0]["image_id"], "repeats"], protect=[root])


# --------------------------------------------------------------------------- compare
@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from harness_adapters.builtin.evaluate import EvalConfig, run_evaluation

    root = tmp_path_factory.mktemp("cmp3")
    world = write_world(root / "data", n_paths=6)
    out = {}
    for agent in ("random", "stop"):
        out[agent] = root / agent
        with open("/dev/null", "w") as devnull:
            run_evaluation(EvalConfig(agent=agent, split=SPLIT, data_dir=world, output=out[agent], progress=False),
                           stream=devnull)
    return world, out


def _episode(world: Path, instr_id: str) -> dict:
    from harness_adapters.builtin.episodes import load_episodes

    return next(e for e in load_episodes(world, SPLIT) if e["instr_id"] == instr_id)


def _teleport(world: Path, instr_id: str) -> list[list[str]]:
    """Start, then straight to the goal: not an edge (the grid's paths are at least two hops)."""
    path = _episode(world, instr_id)["path"]
    assert len(path) > 2
    return [[path[0]], [path[-1]]]


def _input_file(kind: str, folder: Path, entries: list[dict], world: Path) -> tuple[Path, list[str]]:
    """One input of ``kind`` holding ``entries`` (``instr_id`` + nested ``trajectory``); the compare flags it needs."""
    flags = ["--data-dir", str(world)]
    if kind == "duet":
        path = folder / f"detail_{SPLIT}.json"
        path.write_text(json.dumps(entries))
    elif kind == "mapgpt":
        path = folder / "preds"
        path.mkdir()
        for k, e in enumerate(entries):
            (path / f"case_InstrID_{k}_{e['instr_id']}.json").write_text(json.dumps({**e, "a_t": {}, "scan": "grid"}))
        flags += ["--split", SPLIT]
    else:  # leaderboard submission: triples
        path = folder / f"submit_{SPLIT}.json"
        path.write_text(json.dumps([{"instr_id": e["instr_id"],
                                     "trajectory": [[vp, 0.0, 0.0] for step in e["trajectory"] for vp in step]}
                                    for e in entries]))
    return path, flags


@pytest.mark.parametrize("kind", ["duet", "mapgpt", "submission"])
@pytest.mark.parametrize("fault", ["teleport", "wrong_start"])
def test_every_prediction_reader_refuses_impossible_trajectories(runs, tmp_path, kind, fault):
    world, out = runs
    rows = records(out["random"] / "results.jsonl")
    entries = [{"instr_id": r["instr_id"], "trajectory": r["trajectory"]} for r in rows]
    victim = entries[4]["instr_id"]
    if fault == "teleport":
        entries[4]["trajectory"] = _teleport(world, victim)
    else:
        entries[4]["trajectory"] = [["g33" if _episode(world, victim)["path"][0] != "g33" else "g00"]]
    path, flags = _input_file(kind, tmp_path, entries, world)
    names = [victim, "not an edge" if fault == "teleport" else "start"]
    refuse(["compare", out["random"], path, *flags], names=[path.name, *names], protect=[world, out["random"]])


def _forged_run(src: Path, dst: Path, edit) -> Path:
    shutil.copytree(src, dst)
    rows = records(dst / "results.jsonl")
    edit(rows)
    write_records(dst / "results.jsonl", rows)
    return dst


def _forge_success(rows: list[dict]) -> None:
    for row in rows:
        row["metrics"].update(success=1.0, spl=1.0, nav_error=0.0, oracle_success=1.0)


def test_compare_rescores_runs_and_refuses_edited_metrics(runs, tmp_path):
    world, out = runs
    forged = _forged_run(out["stop"], tmp_path / "forged", _forge_success)
    err = refuse(["compare", out["random"], forged, "--data-dir", world], names=["forged", "results.jsonl", "line 1",
                                                                                 "differs from its trajectory"],
                 protect=[forged, world])
    assert "instr_id" in err
    # Without --data-dir the run's own run.json names the data: rescored all the same.
    refuse(["compare", out["random"], forged], names=["differs from its trajectory"], protect=[forged])


def test_compare_refuses_a_teleporting_run_record(runs, tmp_path):
    world, out = runs

    def teleport(rows):
        rows[2]["trajectory"] = _teleport(world, rows[2]["instr_id"])
        rows[2]["metrics"].update(success=1.0, nav_error=0.0)

    forged = _forged_run(out["random"], tmp_path / "tele", teleport)
    victim = records(forged / "results.jsonl")[2]["instr_id"]
    refuse(["compare", forged, out["stop"]], names=[victim, "not an edge"], protect=[forged])


@fuzz_settings(10)
@given(value=st.sampled_from([float("nan"), float("inf"), -float("inf"), "1", None, True, [1.0]]),
       key=st.sampled_from(["success", "spl", "nav_error", "nDTW", "CLS"]), line=st.integers(0, 17),
       with_trajectory=st.booleans())
def test_compare_refuses_non_finite_or_missing_metric_values(runs, tmp_path_factory, value, key, line,
                                                             with_trajectory):
    _, out = runs

    def edit(rows):
        rows[line]["metrics"][key] = value
        if not with_trajectory:
            for row in rows:
                del row["trajectory"]

    forged = _forged_run(out["random"], tmp_path_factory.mktemp("nan") / "run", edit)
    instr_id = records(forged / "results.jsonl")[line]["instr_id"]
    refuse(["compare", forged, out["stop"]], names=["results.jsonl", instr_id, key], protect=[forged])


def test_compare_refuses_duplicate_and_non_string_ids_and_records_without_metrics(runs, tmp_path):
    world, out = runs
    rows = records(out["random"] / "results.jsonl")
    twice = _forged_run(out["random"], tmp_path / "twice", lambda r: r.insert(0, {**r[5], "metrics": {
        **r[5]["metrics"], "success": 1.0}}))
    refuse(["compare", twice, out["stop"]], names=["results.jsonl", rows[5]["instr_id"], "repeats"], protect=[twice])
    numeric = _forged_run(out["random"], tmp_path / "numeric", lambda r: r[3].update(instr_id=3))
    refuse(["compare", numeric, out["stop"]], names=["results.jsonl", "line 4", "must be a string"],
           protect=[numeric])
    nometric = _forged_run(out["random"], tmp_path / "nometric", lambda r: r[1]["metrics"].pop("spl"))
    refuse(["compare", nometric, out["stop"]], names=["results.jsonl", rows[1]["instr_id"], "'spl'"],
           protect=[nometric])
    entries = [{"instr_id": r["instr_id"], "trajectory": r["trajectory"]} for r in rows]
    for kind in ("duet", "mapgpt", "submission"):
        folder = tmp_path / f"dup_{kind}"
        folder.mkdir()
        path, flags = _input_file(kind, folder, [*entries, entries[2]], world)
        refuse(["compare", out["random"], path, *flags], names=[path.name, rows[2]["instr_id"]], protect=[path])
        folder = tmp_path / f"int_{kind}"
        folder.mkdir()
        path, flags = _input_file(kind, folder, [{**entries[0], "instr_id": 7}, *entries[1:]], world)
        refuse(["compare", out["random"], path, *flags], names=[path.name, "instr_id", "string"], protect=[path])


def test_valid_runs_still_compare_and_rescore_to_their_stored_metrics(runs, tmp_path, capsys):
    world, out = runs
    assert run_cli(["compare", out["random"], out["stop"], "--data-dir", world, "--output",
                    tmp_path / "cmp"]).returncode == 0
    payload = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    stored = json.loads((out["random"] / "metrics.json").read_text())
    assert payload["splits"][0]["table"]["random"]["SR"] == stored["sr"]


# --------------------------------------------------------------------------- compare.md (issue 28 item 7)
def test_markdown_separator_cells_have_three_dashes_even_for_one_character_columns(runs, tmp_path):
    table = _markdown(["a", "p"], [["x", "1"], ["y", "1"]])
    rule = table.splitlines()[1]
    cells = [c.strip() for c in rule.strip("|").split("|")]
    assert all(len(c.rstrip(":")) >= 3 and set(c) <= {"-", ":"} for c in cells), rule
    _, out = runs
    assert run_cli(["compare", out["stop"], out["stop"] / "results.jsonl", "--name", "a", "--name", "b",
                    "--output", tmp_path / "cmp"]).returncode == 0
    md = (tmp_path / "cmp" / "compare.md").read_text()
    rules = [line for line in md.splitlines() if line.startswith("| -")]
    assert len(rules) == 2  # the metrics table and the paired table (every p-value "1")
    for line in rules:
        for cell in (c.strip() for c in line.strip("|").split("|")):
            assert cell.count("-") >= 3, line


# --------------------------------------------------------------------------- sharded eval: rank files
def _eval(world: Path, out: Path, agent: str = "random") -> list[str]:
    return ["eval", "--agent", agent, "--split", SPLIT, "--data-dir", world, "--output", out, "--no-progress"]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ranks")
    world = write_world(root / "data", n_paths=6)
    ref = root / "reference"
    assert run_cli(_eval(world, ref)).returncode == 0
    return world, ref


def _killed_sharded_run(ref: Path, folder: Path, header: str | None, edit=None) -> Path:
    """What a sharded run killed mid-way leaves: run.json, part of results.jsonl, rank files."""
    folder.mkdir()
    for name in ("run.json", ".tagavlm.lock"):
        shutil.copy(ref / name, folder / name)
    rows = records(ref / "results.jsonl")
    write_records(folder / "results.jsonl", rows[:5])
    rank1 = rows[5:11]
    if edit is not None:
        edit(rank1)
    write_records(folder / "results.rank1.jsonl", rank1, header or "")
    return folder


def _identity(ref: Path) -> dict:
    run = json.loads((ref / "run.json").read_text())
    return {key: run[key] for key in IDENTITY_FIELDS}


def test_a_genuine_rank_file_folds_into_the_bytes_of_an_uninterrupted_run(reference_run, tmp_path):
    world, ref = reference_run
    folder = _killed_sharded_run(ref, tmp_path / "killed", rank_file_header(_identity(ref)))
    assert run_cli(_eval(world, folder)).returncode == 0
    for name in ("results.jsonl", "metrics.json", f"submit_{SPLIT}.json"):
        assert (folder / name).read_bytes() == (ref / name).read_bytes(), name
    assert not list(folder.glob("results.rank*"))


def test_edited_foreign_or_headerless_rank_files_are_refused(reference_run, tmp_path):
    world, ref = reference_run
    header = rank_file_header(_identity(ref))
    other = rank_file_header({**_identity(ref), "agent": "stop"})
    cases = {
        "edited": (header, lambda rows: rows[2]["metrics"].update(success=1.0, spl=1.0), "stored metrics differ"),
        "teleport": (header, lambda rows: rows[1].update(trajectory=_teleport(world, rows[1]["instr_id"])),
                     "not an edge"),
        "foreign": (other, None, "a rank file of another run"),
        "headerless": (None, None, "no run identity"),
    }
    for name, (head, edit, says) in cases.items():
        folder = _killed_sharded_run(ref, tmp_path / name, head, edit)
        refuse(_eval(world, folder), names=["results.rank1.jsonl", says], protect=[folder])


def test_an_edited_results_jsonl_is_refused_on_resume(reference_run, tmp_path):
    world, ref = reference_run
    folder = tmp_path / "edited"
    shutil.copytree(ref, folder)
    rows = records(folder / "results.jsonl")
    failed = next(r for r in rows if r["metrics"]["success"] == 0.0)
    failed["metrics"]["success"] = 1.0
    write_records(folder / "results.jsonl", rows[:-1])
    (folder / "metrics.json").unlink()
    refuse(_eval(world, folder), names=["results.jsonl", failed["instr_id"], "stored metrics differ"],
           protect=[folder])


# --------------------------------------------------------------------------- connectivity and headings
@pytest.fixture()
def world(tmp_path):
    return write_world(tmp_path / "data", n_paths=4)


def test_a_duplicated_connectivity_image_id_is_refused(world, tmp_path):
    conn = world / "connectivity" / "grid_connectivity.json"
    rows = json.loads(conn.read_text())
    rows[5]["image_id"] = rows[2]["image_id"]
    conn.write_text(json.dumps(rows))
    refuse(_eval(world, tmp_path / "out"), names=["grid_connectivity.json", rows[2]["image_id"], "repeats"],
           protect=[world])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("heading", [1e308, -1e308, 1.7976931348623157e308])
def test_a_heading_that_cannot_snap_to_a_view_is_refused_before_the_run(world, tmp_path, heading):
    path = world / "r2r" / f"R2R_{SPLIT}.json"
    items = json.loads(path.read_text())
    items[1]["heading"] = heading
    path.write_text(json.dumps(items))
    assert math.isfinite(heading)
    refuse(_eval(world, tmp_path / "out"), names=[path.name, f"path_id {items[1]['path_id']}", "'heading'"],
           protect=[world])
    assert not (tmp_path / "out").exists()
