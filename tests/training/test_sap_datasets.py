"""build-sap beyond R2R: ``--dataset r4r`` (navigation samples along the long reference paths) and
``--dataset reverie`` (navigation samples plus one grounding sample per instruction whose target is
visible from the path's last viewpoint), checked against the raw annotation and box files."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness_adapters.builtin.episodes import load_episodes_file
from harness_adapters.builtin.sap_builder import SapBuildConfig, build_sap, dataset_split_source
from harness_adapters.cli import main as tagavlm_main
from harness_adapters.datasets.r4r import make_r4r, write_r4r
from sap_test_helpers import TEST_PROMPT
from tagavlm_plugin.constants import STOP_NODE_ID
from tagavlm_plugin.grounding import ObjectCrop, build_grounding_prompt
from tagavlm_plugin.prompt import IM_END
from tagavlm_plugin.training.dataset import GroundingExample, SapDataset, SapExample
from tagavlm_plugin.training.samples import (
    MANIFEST_FILENAME,
    SAMPLES_FILENAME,
    GroundingSample,
    iter_samples,
    parse_sample,
    read_manifest,
)

REVERIE_HEAD = 40
"""REVERIE train items of the sample (their instructions all have a visible target at the goal)..."""
REVERIE_SKIPPED_ITEMS = (182, 491)
"""...plus two whose target is not visible from the last viewpoint: 182's is not listed there at
all, 491's is listed with an empty ``visible_pos``."""
R4R_INSTRUCTIONS = 60


@pytest.fixture(scope="module")
def reverie_data(data_dir: Path, tmp_path_factory) -> Path:
    """A data dir holding a deterministic sample of real REVERIE train beside the real boxes and graphs."""
    source = data_dir / "reverie"
    if not (source / "REVERIE_train.json").is_file() or not (source / "BBoxes.json").is_file():
        pytest.skip(f"REVERIE data not found at {source}; set TAGAVLM_DATA_DIR to a folder with reverie/ "
                    "(REVERIE_train.json, BBoxes.json) and connectivity/")
    items = json.loads((source / "REVERIE_train.json").read_text(encoding="utf-8"))
    chosen = items[:REVERIE_HEAD] + [items[n] for n in REVERIE_SKIPPED_ITEMS]
    root = tmp_path_factory.mktemp("reverie_data")
    (root / "connectivity").symlink_to(data_dir.resolve() / "connectivity")
    (root / "reverie").mkdir()
    (root / "reverie" / "BBoxes.json").symlink_to(source.resolve() / "BBoxes.json")
    (root / "reverie" / "REVERIE_train.json").write_text(json.dumps(chosen), encoding="utf-8")
    return root


@pytest.fixture(scope="module")
def reverie_built(reverie_data: Path, tmp_path_factory):
    config = SapBuildConfig(sources=(dataset_split_source(reverie_data, "train", "reverie"),))
    out = tmp_path_factory.mktemp("sap") / "reverie_train"
    return config, out, build_sap(config, out)


def _raw_visible(boxes: dict, scan: str, viewpoint: str) -> dict[str, dict]:
    """Objects visible from a viewpoint, straight from BBoxes.json (non-empty visible_pos), file order."""
    return {obj: info for obj, info in boxes.get(f"{scan}_{viewpoint}", {}).items() if info["visible_pos"]}


def _largest(info: dict) -> tuple[int, list[float]]:
    """The (view, box) with the largest box area, the first on ties."""
    best = max(range(len(info["bbox2d"])), key=lambda k: (info["bbox2d"][k][2] * info["bbox2d"][k][3], -k))
    return info["visible_pos"][best], [float(v) for v in info["bbox2d"][best]]


def test_reverie_counts_navigation_grounding_and_skipped(reverie_built, reverie_data, capsys):
    _, out, report = reverie_built
    items = json.loads((reverie_data / "reverie" / "REVERIE_train.json").read_text())
    boxes = json.loads((reverie_data / "reverie" / "BBoxes.json").read_text())
    navigation = sum(len(it["path"]) * len(it["instructions"]) for it in items)
    grounded = [it for it in items if str(it["objId"]) in _raw_visible(boxes, it["scan"], it["path"][-1])]
    grounding = sum(len(it["instructions"]) for it in grounded)
    skipped = sum(len(it["instructions"]) for it in items) - grounding
    assert skipped == sum(len(items[REVERIE_HEAD + k]["instructions"]) for k in range(len(REVERIE_SKIPPED_ITEMS)))
    assert (report.navigation_samples, report.grounding_samples, report.grounding_skipped) == \
        (navigation, grounding, skipped)
    assert report.samples == navigation + grounding and report.stop_samples == report.instructions
    samples = list(iter_samples(out))
    kinds = [isinstance(s, GroundingSample) for s in samples]
    assert sum(kinds) == grounding and len(samples) == navigation + grounding
    counts = read_manifest(out)["counts"]
    assert (counts["grounding_samples"], counts["grounding_skipped"]) == (grounding, skipped)
    assert counts["max_objects"] == max(len(s.objects) for s in samples if isinstance(s, GroundingSample))
    assert read_manifest(out)["sources"][0]["data_files"][0]["path"].endswith("BBoxes.json")
    print(f"REVERIE train sample: {navigation} navigation / {grounding} grounding / {skipped} skipped")


def test_each_instruction_is_its_path_then_its_grounding_sample(reverie_built, reverie_data):
    _, out, _ = reverie_built
    boxes = json.loads((reverie_data / "reverie" / "BBoxes.json").read_text())
    by_id: dict[str, list] = {}
    for s in iter_samples(out):
        by_id.setdefault(s.instr_id, []).append(s)
    checked = 0
    for instr_id, samples in by_id.items():
        navigation = [s for s in samples if not isinstance(s, GroundingSample)]
        assert [s.step for s in navigation] == list(range(len(navigation)))
        assert navigation[-1].is_stop and navigation[-1].label_node_id == STOP_NODE_ID
        assert all(not s.is_stop for s in navigation[:-1])
        target = instr_id.split("_")[1]
        visible = _raw_visible(boxes, navigation[-1].scan, navigation[-1].viewpoint)
        if target not in visible:  # skipped: no grounding sample
            assert len(samples) == len(navigation)
            continue
        grounding = samples[-1]
        assert isinstance(grounding, GroundingSample) and len(samples) == len(navigation) + 1
        assert grounding.target_obj_id == target and grounding.viewpoint == navigation[-1].viewpoint
        assert grounding.step == navigation[-1].step and grounding.instruction == navigation[-1].instruction
        # the candidates are every object visible there, in the boxes' order, each by its largest box
        assert [o["obj_id"] for o in grounding.objects] == list(visible)
        for obj in grounding.objects:
            assert (obj["view_index"], obj["box"]) == _largest(visible[obj["obj_id"]])
        assert grounding.crops()[0] == ObjectCrop(grounding.objects[0]["obj_id"], grounding.viewpoint,
                                                  grounding.objects[0]["view_index"],
                                                  tuple(grounding.objects[0]["box"]))
        checked += 1
    assert checked > 50


def test_grounding_example_prompt_and_answer_name_the_target(reverie_built):
    _, out, _ = reverie_built
    dataset = SapDataset([out], TEST_PROMPT)
    try:
        examples = [dataset[i] for i in range(len(dataset))]
    finally:
        dataset.close()
    grounding = [ex for ex in examples if isinstance(ex, GroundingExample)]
    assert grounding and all(isinstance(ex, SapExample) for ex in examples if ex not in grounding)
    for ex in grounding:
        sample = ex.sample
        index = [o["obj_id"] for o in sample.objects].index(sample.target_obj_id) + 1
        assert ex.answer == f"<obj>{index}</obj>{IM_END}"
        assert ex.prompt.valid_actions[f"<obj>{index}</obj>"] == sample.target_obj_id
        assert ex.prompt.text == build_grounding_prompt(sample.instruction, sample.crops()).text
        assert ex.num_images == len(sample.objects) == ex.prompt.text.count("<image>")
    assert any(ex.answer != f"<obj>1</obj>{IM_END}" for ex in grounding)  # not always the first object


def test_reverie_rerun_is_identical_and_resume_cuts_inside_grounding_lines(reverie_built, tmp_path):
    config, out, report = reverie_built
    reference = (out / SAMPLES_FILENAME).read_bytes(), (out / MANIFEST_FILENAME).read_bytes()
    fresh = tmp_path / "fresh"
    build_sap(config, fresh)
    assert ((fresh / SAMPLES_FILENAME).read_bytes(), (fresh / MANIFEST_FILENAME).read_bytes()) == reference
    data = reference[0]
    lines = data.splitlines(keepends=True)
    grounding_lines = [k for k, line in enumerate(lines) if line.startswith(b'{"kind":"grounding"')]
    cut_line = grounding_lines[len(grounding_lines) // 2]
    cut = sum(len(line) for line in lines[:cut_line]) + 40  # inside a grounding line
    (fresh / SAMPLES_FILENAME).write_bytes(data[:cut])
    manifest = json.loads(reference[1])
    manifest["status"] = "in_progress"
    del manifest["counts"]
    (fresh / MANIFEST_FILENAME).write_text(json.dumps(manifest))
    resumed = build_sap(config, fresh)
    assert 0 < resumed.resumed_instructions < report.instructions
    assert (resumed.grounding_samples, resumed.grounding_skipped) == (report.grounding_samples,
                                                                      report.grounding_skipped)
    assert ((fresh / SAMPLES_FILENAME).read_bytes(), (fresh / MANIFEST_FILENAME).read_bytes()) == reference


def test_bad_grounding_lines_are_named():
    good = {"kind": "grounding", "instr_id": "1_2_0", "source": "s", "scan": "x", "step": 3, "instruction": "go",
            "viewpoint": "v", "objects": [{"obj_id": "2", "view_index": 5, "box": [1.0, 2.0, 3.0, 4.0]}],
            "target_obj_id": "2"}
    assert isinstance(parse_sample(json.dumps(good), "f:1"), GroundingSample)
    cases = [({"target_obj_id": "9"}, "target_obj_id '9' is not one of the objects"),
             ({"objects": []}, "'objects' must be a non-empty list"),
             ({"objects": [{"obj_id": "2", "view_index": 36, "box": [1, 2, 3, 4]}]}, r"objects\[0\].view_index"),
             ({"objects": [{"obj_id": "2", "view_index": 1, "box": [1, 2, 0, 4]}]}, r"objects\[0\].box"),
             ({"kind": "other"}, "unknown sample kind 'other'")]
    for change, message in cases:
        with pytest.raises(ValueError, match=f"^f:1: .*{message}"):
            parse_sample(json.dumps({**good, **change}), "f:1")
    broken = dict(good)
    del broken["objects"]
    with pytest.raises(ValueError, match="^f:1: missing key 'objects'"):
        parse_sample(json.dumps(broken), "f:1")


def test_r4r_navigation_samples_along_the_long_reference_paths(data_dir, tmp_path, capsys):
    root = tmp_path / "data"
    root.mkdir()
    for name in ("r2r", "connectivity"):
        (root / name).symlink_to(data_dir.resolve() / name)
    r4r_file = root / "r4r" / "R4R_val_seen.json"
    write_r4r(make_r4r(data_dir, "val_seen"), r4r_file)
    episodes = load_episodes_file(r4r_file)[:R4R_INSTRUCTIONS]
    out = tmp_path / "sap"
    argv = ["build-sap", "--data-dir", str(root), "--dataset", "r4r", "--split", "val_seen",
            "--max-instructions", str(R4R_INSTRUCTIONS), "--output", str(out), "--no-progress"]
    assert tagavlm_main(argv) == 0
    printed = capsys.readouterr().out
    expected = sum(len(ep["path"]) for ep in episodes)
    assert f"{expected} SAP samples ({R4R_INSTRUCTIONS} stop) from {R4R_INSTRUCTIONS} instructions" in printed
    assert "grounding" not in printed
    samples = list(iter_samples(out))
    assert len(samples) == expected and not any(isinstance(s, GroundingSample) for s in samples)
    assert [s.viewpoint for s in samples if s.instr_id == episodes[0]["instr_id"]] == episodes[0]["path"]
    assert max(len(ep["path"]) for ep in episodes) > 7  # longer than any R2R path
    manifest = read_manifest(out)
    assert manifest["sources"][0]["name"] == "r4r_val_seen" and "grounding_samples" not in manifest["counts"]
    assert manifest["config"]["sources"][0]["dataset"] == "r4r"


def test_unknown_dataset_is_a_one_line_error_naming_the_field(data_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert tagavlm_main(["build-sap", "--data-dir", str(data_dir), "--dataset", "nope", "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("tagavlm build-sap: error: dataset: unknown dataset 'nope' (available: ")
    assert all(name in err for name in ("r2r", "r4r", "reverie"))
    assert not out.exists()
    assert tagavlm_main(["build-sap", "--data-dir", str(data_dir), "--dataset", "r4r", "--split", "val_seen",
                         "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tagavlm build-sap: error: unknown R4R split 'val_seen'") and err.count("\n") == 1
    assert not out.exists()
    assert tagavlm_main(["build-sap", "--data-dir", str(data_dir), "--split", "test", "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert "R2R_test.json: instruction " in err and "SAP needs full paths" in err and err.count("\n") == 1
    assert not out.exists()  # refused before the output folder is made
