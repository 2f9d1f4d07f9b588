"""The tiny TagaVLM through ``tagavlm eval --dataset reverie`` on the synthetic REVERIE split: the
grounding step runs end to end on rendered images and the submission carries ``predObjId``."""
from __future__ import annotations

import json

import pytest

from harness_adapters.builtin.evaluate import EvalConfig, run_evaluation
from harness_adapters.datasets import get_dataset
from harness_adapters.datasets.reverie import NO_OBJECT
from harness_adapters.synthetic import RenderConfig, WorldConfig, generate_world
from harness_adapters.synthetic.objects import generate_reverie
from tagavlm_plugin.config_utils import to_dict
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config, tiny_tokenizer

SMALL = WorldConfig(
    seed=3, seen_houses=1, unseen_houses=1, train_paths_per_house=2, val_paths_per_house=3,
    render=RenderConfig(view_width=32, view_height=24, skybox_face=24),
)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    info = generate_world(root, SMALL)
    generate_reverie(root, SMALL)
    checkpoint = tmp_path_factory.mktemp("tiny")
    TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval().save_pretrained(checkpoint)
    tiny_tokenizer().save_pretrained(checkpoint)
    return info, checkpoint


def test_tiny_tagavlm_grounds_an_object_at_every_stop_and_writes_pred_obj_id(world, tmp_path, capsys):
    info, checkpoint = world
    out = tmp_path / "run"
    options = {"checkpoint": str(checkpoint), "image_store": to_dict(info.image_store_config()), "device": "cpu"}
    cfg = EvalConfig(dataset="reverie", agent="tagavlm", split="val_unseen", data_dir=info.root, output=out,
                     batch_size=3, max_decisions=4, agent_options=options, progress=False)
    outcome = run_evaluation(cfg)
    records = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(records) == outcome.episodes > 0
    boxes = get_dataset("reverie").object_boxes(info.root)
    grounded = 0
    for record in records:
        stop = record["trajectory"][-1][-1]
        visible = boxes.visible(record["scan"], stop)
        if visible:
            assert record["pred_obj_id"] in visible, record["instr_id"]
            grounded += 1
        else:
            assert record["pred_obj_id"] is None
    assert grounded > 0
    submission = json.loads((out / "submit_val_unseen.json").read_text())
    for entry, record in zip(submission, records):
        assert entry["predObjId"] == (NO_OBJECT if record["pred_obj_id"] is None else int(record["pred_obj_id"]))
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"rgs", "rgspl", "sr", "spl"} <= set(metrics) and metrics["fidelity"]["grounding"] == "ours"
    assert "RGS" in capsys.readouterr().out
