"""Dataset and collator: inference-identical prompts, answer-only labels, left padding, padded
node distances, node images through an image store, and the logits_to_keep loss shortcut."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from transformers import AutoTokenizer

from harness_adapters.builtin.env import R2RBatchEnv
from sap_test_helpers import TEST_PROMPT, TINY_MAX_POSITIONS, one_thread
from tagavlm_plugin.image_stores import ImageStoreConfig, node_image, open_image_store
from tagavlm_plugin.modeling import IGNORE_INDEX, TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config
from tagavlm_plugin.prompt import IM_END, build_prompt
from tagavlm_plugin.tokenization import image_token_id
from tagavlm_plugin.topo_map import CandidateObs, TopoMap
from tagavlm_plugin.training.collator import SapCollator
from tagavlm_plugin.training.dataset import GlobalBatchPlan, SapDataset
from tagavlm_plugin.training.recipe import answer_loss_sum


@pytest.fixture(scope="module")
def tokenizer(tokenizer_dir: Path):
    return AutoTokenizer.from_pretrained(str(tokenizer_dir))


@pytest.fixture(scope="module")
def model_config(tokenizer):
    return tiny_config(text={"vocab_size": len(tokenizer), "max_position_embeddings": TINY_MAX_POSITIONS},
                       image_token_id=image_token_id(tokenizer), star_init="normal")


@pytest.fixture(scope="module")
def store(views_dir: Path):
    return open_image_store(ImageStoreConfig(kind="views", path=views_dir, ext="png"))


@pytest.fixture(scope="module")
def dataset(sap_dir: Path):
    return SapDataset([sap_dir], TEST_PROMPT)


@pytest.fixture(scope="module")
def collator(tokenizer, model_config, store):
    return SapCollator.for_model(tokenizer, model_config, store, TINY_MAX_POSITIONS)


def test_prompts_are_byte_identical_to_the_agent_path(dataset, data_dir):
    """The dataset's prompt equals build_prompt on the map an agent builds live in the harness."""
    env = R2RBatchEnv(data_dir, "train", batch_size=1)
    first = dataset.sample(0)
    item = env.by_instr_id[first.instr_id]
    obs = env.reset(batch=[item])[0]
    topo = TopoMap()
    for step in range(len(item["path"])):
        topo.update(obs["viewpoint"], obs["position"],
                    [CandidateObs(c["viewpointId"], c["position"], c["pointId"]) for c in obs["candidate"]])
        example = dataset[step]
        assert example.sample.step == step and example.sample.instr_id == item["instr_id"]
        live = build_prompt(item["instruction"], topo, TEST_PROMPT)
        assert example.prompt.text == live.text
        assert example.prompt.viewpoints == live.viewpoints
        assert example.answer == live.answer_text(example.sample.label_viewpoint)
        assert example.answer.endswith(IM_END)
        if step + 1 < len(item["path"]):
            cand = next(c for c in obs["candidate"] if c["viewpointId"] == item["path"][step + 1])
            env.teleport(0, cand["viewpointId"], cand["pointId"])
            obs = env.observation(0)


def test_labels_cover_only_the_answer_and_rows_are_left_padded(dataset, collator, tokenizer):
    examples = [dataset[i] for i in (0, 3, len(dataset) - 1)]  # a move, a move, a stop
    batch = collator(examples)
    processor = collator.processor
    end_id = tokenizer.convert_tokens_to_ids(IM_END)
    for b, ex in enumerate(examples):
        prompt_ids = processor.encode_text(ex.prompt.text)
        answer_ids = processor.encode_text(ex.answer)
        row = prompt_ids + answer_ids
        width = batch.input_ids.shape[1]
        assert batch.input_ids[b, width - len(row):].tolist() == row
        assert batch.attention_mask[b].tolist() == [0] * (width - len(row)) + [1] * len(row)
        assert (batch.input_ids[b, : width - len(row)] == processor.pad_token_id).all()
        supervised = batch.labels[b] != IGNORE_INDEX
        assert supervised.sum().item() == len(answer_ids)
        assert supervised[-len(answer_ids):].all()  # the answer ends the row
        assert batch.labels[b, -len(answer_ids):].tolist() == answer_ids
        assert answer_ids[-1] == end_id  # the closing ChatML token is trained
        assert tokenizer.decode(answer_ids) == ex.answer
    assert batch.num_target_tokens == sum(len(processor.encode_text(ex.answer)) for ex in examples)
    assert batch.answer_width == max(len(processor.encode_text(ex.answer)) for ex in examples)
    assert examples[-1].answer.startswith("<stop>")


def test_node_distances_are_padded_per_row_and_images_follow_node_order(dataset, collator, store):
    examples = [dataset[0], dataset[len(dataset) - 1]]  # few nodes, then many nodes
    batch = collator(examples)
    most = max(len(ex.prompt.nodes) for ex in examples)
    assert batch.node_distances.shape == (2, most, most)
    for b, ex in enumerate(examples):
        n = len(ex.prompt.nodes)
        np.testing.assert_allclose(batch.node_distances[b, :n, :n].numpy(), ex.prompt.node_distances, rtol=1e-6)
        assert (batch.node_distances[b, n:, :] == 0).all() and (batch.node_distances[b, :, n:] == 0).all()
    nodes = [(ex.scan, node) for ex in examples for node in ex.prompt.nodes]
    assert batch.pixel_values.shape[0] == len(nodes) == int((batch.input_ids == collator.image_token_id).sum())
    composite = [k for k, (_, node) in enumerate(nodes) if len(node.image.views) > 1]
    assert composite, "expected a candidate seen from two visited nodes (a composed view strip)"
    for k in [0, composite[0], len(nodes) - 1]:
        scan, node = nodes[k]
        expected = collator.processor.image_processor([node_image(store, scan, node.image)])[0]
        torch.testing.assert_close(batch.pixel_values[k], expected)


def test_too_long_sample_is_an_error_naming_it(dataset, tokenizer, model_config, store):
    short = SapCollator.for_model(tokenizer, model_config, store, max_length=64)
    with pytest.raises(ValueError, match=f"sample {dataset.sample(0).instr_id} step 0: .*data.max_length=64"):
        short([dataset[0]])


def test_answer_loss_on_kept_logits_equals_the_full_cross_entropy(dataset, collator, model_config):
    """The recipe computes logits only for the last answer_width + 1 positions; that must equal the
    model's own cross-entropy over the full (expanded) sequence with the same labels."""
    torch.manual_seed(0)
    model = TagaVLMForConditionalGeneration(model_config).eval()
    batch = collator([dataset[i] for i in (0, 2, len(dataset) - 1)])
    with one_thread(), torch.no_grad():
        full = model(**batch.model_inputs(), labels=batch.labels)
        kept = model(**batch.model_inputs(), logits_to_keep=batch.answer_width + 1)
    total = answer_loss_sum(kept.logits, batch.labels, batch.answer_width)
    torch.testing.assert_close(total / batch.num_target_tokens, full.loss, rtol=1e-5, atol=1e-6)


def test_global_batch_plan_is_independent_of_the_process_split():
    one = GlobalBatchPlan(num_samples=10, effective_batch_size=4, per_device_batch_size=2, world_size=1, seed=3)
    two = GlobalBatchPlan(num_samples=10, effective_batch_size=4, per_device_batch_size=1, world_size=2, seed=3)
    for step in range(6):  # crosses epoch boundaries (10 samples, 4 per step)
        single = one.micro_batches(step, 0)
        split = [two.micro_batches(step, r) for r in range(2)]
        for m in range(2):
            assert sorted(single[m]) == sorted(split[0][m] + split[1][m])
    stream = one.stream(0, 30)
    for epoch in range(3):
        assert sorted(stream[epoch * 10:(epoch + 1) * 10]) == list(range(10))  # each epoch a permutation
    assert stream[:10] != stream[10:20]  # reshuffled per epoch
    assert one.stream(17, 5) == stream[17:22]  # resuming mid-stream reads the same samples
    with pytest.raises(ValueError, match="not a multiple"):
        GlobalBatchPlan(num_samples=10, effective_batch_size=3, per_device_batch_size=2, world_size=1, seed=0)


def test_dataset_reports_bad_lines_with_file_and_key(tmp_path, sap_dir):
    line = (sap_dir / "samples.jsonl").read_text().splitlines()[0]
    data = json.loads(line)
    del data["graph"]
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(data) + "\n")
    with pytest.raises(ValueError, match=r"bad.jsonl \(sample 0\): missing key 'graph'"):
        SapDataset([bad]).sample(0)
    with pytest.raises(FileNotFoundError, match="build-sap"):
        SapDataset([tmp_path / "nothing"])
