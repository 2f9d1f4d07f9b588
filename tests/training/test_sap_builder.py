"""SAP builder on real R2R train: one sample per ground-truth step, stop exactly at the goal, the
same topological map the agent builds in the built-in harness, byte-identical and resumable output."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from harness_adapters.builtin.env import R2RBatchEnv
from harness_adapters.builtin.episodes import load_episodes
from harness_adapters.builtin.sap_builder import (
    SapBuildConfig,
    augmentation_source,
    build_sap,
    r2r_split_source,
)
from tagavlm_plugin.constants import STOP_NODE_ID
from tagavlm_plugin.topo_map import CandidateObs, TopoMap
from tagavlm_plugin.training.samples import MANIFEST_FILENAME, SAMPLES_FILENAME, iter_samples, read_manifest

N_INSTRUCTIONS = 120
"""Instructions per test build: enough for many scans and path lengths, fast on 2 cores."""


@pytest.fixture(scope="module")
def train_source(data_dir: Path):
    return r2r_split_source(data_dir, "train")


@pytest.fixture(scope="module")
def built(tmp_path_factory, train_source):
    out = tmp_path_factory.mktemp("sap") / "r2r_train"
    config = SapBuildConfig(sources=(train_source,), max_instructions=N_INSTRUCTIONS)
    report = build_sap(config, out)
    return config, out, report


def test_one_sample_per_gt_step_and_stop_exactly_at_goal(built, data_dir):
    _, out, report = built
    episodes = load_episodes(data_dir, "train")[:N_INSTRUCTIONS]
    samples = list(iter_samples(out))
    assert len(samples) == sum(len(ep["path"]) for ep in episodes) == report.samples
    assert report.stop_samples == N_INSTRUCTIONS == report.instructions
    by_id: dict[str, list] = {}
    for s in samples:
        by_id.setdefault(s.instr_id, []).append(s)
    assert list(by_id) == [ep["instr_id"] for ep in episodes]  # source order, no duplicates
    for ep in episodes:
        steps = by_id[ep["instr_id"]]
        path = ep["path"]
        assert [s.step for s in steps] == list(range(len(path)))
        assert [s.viewpoint for s in steps] == path
        for s in steps[:-1]:
            assert not s.is_stop
            assert s.label_viewpoint == path[s.step + 1]
            assert s.node_order[s.label_node_id - 1] == s.label_viewpoint
        assert steps[-1].is_stop and steps[-1].label_node_id == STOP_NODE_ID
        assert steps[-1].viewpoint == path[-1]
        assert all(s.instruction == ep["instruction"] and s.scan == ep["scan"] for s in steps)


def test_samples_hold_the_map_the_agent_builds_in_the_harness(built, data_dir):
    """Walk the built-in env along the ground truth, updating a TopoMap from its observations the
    way the agent does; every sample must hold exactly that map, order, images and distances."""
    _, out, _ = built
    env = R2RBatchEnv(data_dir, "train", batch_size=1)
    samples = list(iter_samples(out))
    checked = 0
    for item in env.data[:25]:
        obs = env.reset(batch=[item])[0]
        topo = TopoMap()
        mine = [s for s in samples if s.instr_id == item["instr_id"]]
        for step, sample in enumerate(mine):
            topo.update(obs["viewpoint"], obs["position"],
                        [CandidateObs(c["viewpointId"], c["position"], c["pointId"]) for c in obs["candidate"]])
            assert sample.graph == json.loads(json.dumps(topo.to_dict()))
            assert sample.node_order == topo.node_order()
            np.testing.assert_allclose(np.array(sample.node_distances), topo.distance_matrix(), atol=1e-4)
            for vp, image in zip(sample.node_order, sample.node_images):
                assert image["viewpoint"] == vp
                if topo.is_visited(vp):
                    assert image == {"kind": "panorama", "viewpoint": vp}
                else:
                    assert image["kind"] == "views"
                    assert [tuple(v) for v in image["views"]] == topo.candidate_views(vp)
            rebuilt = TopoMap.from_dict(sample.graph)
            np.testing.assert_allclose(rebuilt.distance_matrix(), topo.distance_matrix(), atol=1e-9)
            if step + 1 < len(item["path"]):
                nxt = item["path"][step + 1]
                cand = next(c for c in obs["candidate"] if c["viewpointId"] == nxt)
                env.teleport(0, nxt, cand["pointId"])
                obs = env.observation(0)
            checked += 1
    assert checked > 100


def test_manifest_counts_sources_and_hashes(built, train_source):
    config, out, report = built
    manifest = read_manifest(out)
    assert manifest["status"] == "complete"
    assert manifest["config_hash"] == config.config_hash()
    assert manifest["counts"]["samples"] == report.samples
    assert manifest["counts"]["stop_samples"] == N_INSTRUCTIONS
    (source,) = manifest["sources"]
    assert source["annotations"] == str(train_source.annotations)
    assert len(source["annotations_sha256"]) == 64 and len(source["connectivity_sha256"]) == 64
    assert not any("time" in key for key in manifest)  # no timestamps: reruns are byte-identical


def test_rerun_is_byte_identical_and_resume_drops_partial_instructions(built, tmp_path):
    config, out, report = built
    reference = (out / SAMPLES_FILENAME).read_bytes(), (out / MANIFEST_FILENAME).read_bytes()

    fresh = tmp_path / "fresh"
    build_sap(config, fresh)
    assert ((fresh / SAMPLES_FILENAME).read_bytes(), (fresh / MANIFEST_FILENAME).read_bytes()) == reference

    # A complete folder: the rerun replays nothing and changes nothing.
    again = build_sap(config, fresh)
    assert again.resumed_instructions == N_INSTRUCTIONS and again.samples == report.samples
    assert (fresh / SAMPLES_FILENAME).read_bytes() == reference[0]

    # Killed mid-write: cut inside a line in the middle of the file, with the manifest still
    # saying "in progress". The rerun keeps the whole instructions before the cut and finishes.
    data = reference[0]
    cut = len(data) // 2 + 17
    (fresh / SAMPLES_FILENAME).write_bytes(data[:cut])
    manifest = json.loads(reference[1])
    manifest["status"] = "in_progress"
    del manifest["counts"]
    (fresh / MANIFEST_FILENAME).write_text(json.dumps(manifest))
    resumed = build_sap(config, fresh)
    assert 0 < resumed.resumed_instructions < N_INSTRUCTIONS
    assert ((fresh / SAMPLES_FILENAME).read_bytes(), (fresh / MANIFEST_FILENAME).read_bytes()) == reference


def test_rerun_with_another_config_is_refused(built, train_source):
    _, out, _ = built
    other = SapBuildConfig(sources=(train_source,), max_instructions=N_INSTRUCTIONS + 1)
    with pytest.raises(ValueError, match="config_hash"):
        build_sap(other, out)


def test_augmentation_source_with_its_own_connectivity(tmp_path, data_dir):
    """An augmentation file in R2R format (here: a slice of val_seen) next to its connectivity."""
    items = json.loads((data_dir / "r2r" / "R2R_val_seen.json").read_text())[:5]
    aug = tmp_path / "my_aug.json"
    aug.write_text(json.dumps(items))
    source = augmentation_source(aug, data_dir / "connectivity", "aug_0_my_aug")
    report = build_sap(SapBuildConfig(sources=(source,)), tmp_path / "out")
    assert report.samples == sum(len(it["path"]) * len(it["instructions"]) for it in items)
    assert {s.source for s in iter_samples(tmp_path / "out")} == {"aug_0_my_aug"}
    with pytest.raises(FileNotFoundError, match="augmentation connectivity"):
        augmentation_source(aug, tmp_path, "x")


def test_path_that_leaves_the_graph_names_the_instruction(tmp_path, data_dir):
    items = json.loads((data_dir / "r2r" / "R2R_val_seen.json").read_text())[:1]
    items[0]["path"] = [items[0]["path"][0], items[0]["path"][-1]]  # a jump across the house, not an edge
    aug = tmp_path / "bad.json"
    aug.write_text(json.dumps(items))
    source = augmentation_source(aug, data_dir, "bad")
    with pytest.raises(ValueError, match=f"path_id {items[0]['path_id']}: 'path' step 0 .* is not an edge"):
        build_sap(SapBuildConfig(sources=(source,)), tmp_path / "out")


def test_bad_augmentation_entry_names_the_augmentation_file(tmp_path, data_dir):
    """Validation errors name the user's file and path_id, not an intermediate copy or link."""
    items = json.loads((data_dir / "r2r" / "R2R_val_seen.json").read_text())[:3]
    items[1]["path"][-1] = "not_a_viewpoint"
    aug = tmp_path / "bad_vp.json"
    aug.write_text(json.dumps(items))
    source = augmentation_source(aug, data_dir, "bad_vp")
    with pytest.raises(ValueError,
                       match=rf"^{re.escape(str(aug))}: path_id {items[1]['path_id']}: viewpoint 'not_a_viewpoint'"):
        build_sap(SapBuildConfig(sources=(source,)), tmp_path / "out")
    assert not (tmp_path / "out" / MANIFEST_FILENAME).exists()  # refused before anything is written


def test_build_sap_command_line(tmp_path, data_dir, capsys):
    from harness_adapters.cli import main

    out = tmp_path / "cli"
    argv = ["build-sap", "--data-dir", str(data_dir), "--split", "val_seen", "--max-instructions", "3",
            "--output", str(out), "--no-progress"]
    assert main(argv) == 0
    assert "SAP samples (3 stop) from 3 instructions (0 already built)" in capsys.readouterr().out
    assert main(argv) == 0  # rerun: nothing left to build
    assert "(3 already built)" in capsys.readouterr().out
    assert main(["build-sap", "--data-dir", str(data_dir), "--aug", "a.json", "--output", str(out)]) == 2
    assert "1 --aug file(s) but 0 --aug-connectivity" in capsys.readouterr().err
    assert main(["build-sap", "--data-dir", str(data_dir), "--split", "nope", "--output", str(out)]) == 2
    assert "unknown split 'nope'" in capsys.readouterr().err
