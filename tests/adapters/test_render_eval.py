"""`tagavlm eval` runs the TagaVLM agent on a Matterport-layout skybox folder with `kind: skybox_render`.

The only image inputs are ``{scan}/matterport_skybox_images/{vp}_skybox_small.jpg`` strips (no view
folder, no HDF5, no MatterSim): candidate views are rendered on demand, panoramas cut from the strips.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from harness_adapters.cli import main
from harness_adapters.synthetic.world import WorldConfig, generate_world
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config, tiny_tokenizer
from tests.skybox_helpers import count_rendering_calls, files_other_than_strips, write_random_strips

FACE = 16
EPISODES = 3
RENDER_W, RENDER_H = 32, 24


@pytest.fixture(scope="module")
def matterport_world(tmp_path_factory) -> tuple[Path, Path]:
    """A synthetic world's graphs and episodes, plus skybox strips laid out as the Matterport download."""
    root = tmp_path_factory.mktemp("world")
    info = generate_world(root, WorldConfig(seen_houses=1, unseen_houses=1, train_paths_per_house=1,
                                            val_paths_per_house=2), images=False)
    scans_dir = root / "matterport_scans"
    nodes = [(path.name[:-len("_connectivity.json")], item["image_id"])
             for path in sorted(info.connectivity_dir.glob("*_connectivity.json"))
             for item in json.loads(path.read_text())]
    write_random_strips(scans_dir, nodes, FACE)
    return info.root, scans_dir


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("tiny_tagavlm")
    torch.manual_seed(0)
    TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval().save_pretrained(folder)
    tiny_tokenizer().save_pretrained(folder)
    return folder


def test_eval_runs_tagavlm_on_rendered_skybox_views(matterport_world, checkpoint, tmp_path, monkeypatch) -> None:
    root, scans_dir = matterport_world
    assert not files_other_than_strips(scans_dir)
    calls = count_rendering_calls(monkeypatch)
    config = {
        "agent": "tagavlm", "split": "val_unseen", "data_dir": str(root), "max_episodes": EPISODES,
        "batch_size": 1, "progress": False,
        "agent_options": {"checkpoint": str(checkpoint), "image_store": {
            "kind": "skybox_render", "path": str(scans_dir), "connectivity": str(root / "connectivity"),
            "render_width": RENDER_W, "render_height": RENDER_H}},
    }
    cfg_file = tmp_path / "eval.yaml"
    cfg_file.write_text(yaml.safe_dump(config))
    out = tmp_path / "run"
    assert main(["eval", "--config", str(cfg_file), "--output", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == EPISODES and metrics["agent"] == "tagavlm"
    assert calls["view"] > 0 and calls["panorama"] > 0, "node images must come from the rendering store"
