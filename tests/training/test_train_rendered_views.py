"""SAP training with ``image_store.kind: skybox_render``: the only images are Matterport-layout skybox strips.

Issue 17's promise (R2R annotations, connectivity, skyboxes and a checkpoint are all a user needs)
holds for training too: node images are rendered on demand from the strips, here under the recipe's
background collation threads (``data.num_workers: 2``), which share one renderer.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from harness_adapters.camera_poses import open_image_store
from sap_test_helpers import read_metrics, train_config_dict, train_to_end
from tagavlm_plugin.config_utils import from_dict
from tagavlm_plugin.training.config import TrainConfig
from tagavlm_plugin.training.recipe import FINAL_DIRNAME
from tagavlm_plugin.training.samples import iter_samples
from tests.skybox_helpers import count_rendering_calls, files_other_than_strips, write_random_strips

FACE = 16
STEPS = 2


@pytest.fixture(scope="module")
def skybox_scans(tmp_path_factory, sap_dir: Path) -> Path:
    """``{scans}/{scan}/matterport_skybox_images/{vp}_skybox_small.jpg`` for every node of the SAP fixture."""
    root = tmp_path_factory.mktemp("matterport_scans")
    write_random_strips(root, sorted({(s.scan, vp) for s in iter_samples(sap_dir) for vp in s.node_order}), FACE)
    return root


def test_training_renders_node_images_from_skyboxes(tmp_path, monkeypatch, sap_dir, skybox_scans, tokenizer_dir,
                                                    data_dir):
    assert not files_other_than_strips(skybox_scans)
    rendered = count_rendering_calls(monkeypatch)
    run = tmp_path / "run"
    cfg = from_dict(TrainConfig, train_config_dict(
        run, sap_dir, skybox_scans, tokenizer_dir, max_steps=STEPS,
        data={"num_workers": 2, "image_store": {
            "kind": "skybox_render", "path": str(skybox_scans), "connectivity": str(data_dir / "connectivity"),
            "render_width": 32, "render_height": 24}},
    ))
    train_to_end(cfg, image_store=open_image_store(cfg.data.image_store))  # the harness reads the camera poses
    steps = [row for row in read_metrics(run) if "loss" in row]
    assert len(steps) == STEPS and all(math.isfinite(row["loss"]) for row in steps)
    assert (run / FINAL_DIRNAME).is_dir()
    assert rendered["view"] > 0 and rendered["panorama"] > 0, "node images must come from the rendering store"
