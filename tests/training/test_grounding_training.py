"""Training on grounding samples: the synthetic world's REVERIE split built with ``build-sap
--dataset reverie`` (navigation + grounding samples), collated with object crops and no STAR
distances, and trained by the unchanged recipe end to end (finite, decreasing loss)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from transformers import AutoTokenizer

from harness_adapters.builtin.sap_builder import SapBuildConfig, build_sap, dataset_split_source
from harness_adapters.synthetic import RenderConfig, WorldConfig, generate_world
from harness_adapters.synthetic.objects import generate_reverie
from sap_test_helpers import TEST_PROMPT, TINY_MAX_POSITIONS, TINY_VOCAB, read_metrics, train_config_dict, train_to_end
from tagavlm_plugin.config_utils import from_dict
from tagavlm_plugin.grounding import GroundingConfig, object_image
from tagavlm_plugin.image_stores import ImageStoreConfig, node_image, open_image_store
from tagavlm_plugin.modeling import IGNORE_INDEX
from tagavlm_plugin.presets import tiny_config
from tagavlm_plugin.tokenization import image_token_id, train_tiny_tokenizer
from tagavlm_plugin.training.collator import SapCollator
from tagavlm_plugin.training.config import TrainConfig
from tagavlm_plugin.training.dataset import GroundingExample, SapDataset
from tagavlm_plugin.training.samples import SAMPLES_FILENAME

WORLD = WorldConfig(seed=3, seen_houses=1, unseen_houses=1, train_paths_per_house=3, val_paths_per_house=1,
                    render=RenderConfig(view_width=32, view_height=24, skybox_face=24))
GROUNDING_SYSTEM_PROMPT = "Pick the named object. Answer <obj>k</obj>."
GROUNDING = GroundingConfig(system_prompt=GROUNDING_SYSTEM_PROMPT)
STEPS = 5


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world")
    generate_world(root, WORLD)
    generate_reverie(root, WORLD)
    return root


@pytest.fixture(scope="module")
def sap_dir(world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sap") / "reverie_train"
    report = build_sap(SapBuildConfig(sources=(dataset_split_source(world, "train", "reverie"),)), out)
    assert report.grounding_samples > 0 and report.navigation_samples > report.grounding_samples
    return out


@pytest.fixture(scope="module")
def tokenizer_dir(sap_dir, tmp_path_factory) -> Path:
    dataset = SapDataset([sap_dir], TEST_PROMPT, GROUNDING)
    try:
        texts = [text for i in range(len(dataset)) for text in (dataset[i].prompt.text, dataset[i].answer)]
    finally:
        dataset.close()
    out = tmp_path_factory.mktemp("tokenizer")
    train_tiny_tokenizer(texts, vocab_size=TINY_VOCAB).save_pretrained(str(out))
    return out


@pytest.fixture(scope="module")
def parts(world, sap_dir, tokenizer_dir):
    tokenizer = AutoTokenizer.from_pretrained(str(tokenizer_dir))
    config = tiny_config(text={"vocab_size": len(tokenizer), "max_position_embeddings": TINY_MAX_POSITIONS},
                         image_token_id=image_token_id(tokenizer), star_init="normal")
    store = open_image_store(ImageStoreConfig(kind="views", path=world / "images", ext="png"))
    collator = SapCollator.for_model(tokenizer, config, store, TINY_MAX_POSITIONS)
    dataset = SapDataset([sap_dir], TEST_PROMPT, GROUNDING)
    yield dataset, collator, store
    dataset.close()


def test_grounding_rows_hold_object_crops_no_distances_and_answer_labels(parts):
    dataset, collator, store = parts
    examples = [dataset[i] for i in range(len(dataset))]
    grounding = next(i for i, ex in enumerate(examples) if isinstance(ex, GroundingExample))
    navigation = grounding - 1  # the stop sample of the same instruction
    rows = [examples[navigation], examples[grounding]]
    batch = collator(rows)
    nav, obj = rows
    assert obj.prompt.text.startswith("<|im_start|>system\n" + GROUNDING_SYSTEM_PROMPT)
    # images: the navigation row's node images, then the grounding row's crops of the store's views
    assert batch.pixel_values.shape[0] == nav.num_images + obj.num_images
    expected = collator.processor.image_processor(
        [node_image(store, nav.scan, node.image) for node in nav.prompt.nodes]
        + [object_image(store, obj.scan, crop) for crop in obj.prompt.objects])
    torch.testing.assert_close(batch.pixel_values, expected)
    # distances: the navigation row's as before, the grounding row all zero (no STAR bias)
    alone = collator([nav])
    n = nav.num_images
    torch.testing.assert_close(batch.node_distances[0, :n, :n], alone.node_distances[0])
    assert (batch.node_distances[1] == 0).all()
    # labels: the answer tokens only, the target's <obj>k</obj> and <|im_end|>
    answer_ids = collator.processor.encode_text(obj.answer)
    supervised = batch.labels[1] != IGNORE_INDEX
    assert supervised.sum().item() == len(answer_ids)
    assert batch.labels[1, -len(answer_ids):].tolist() == answer_ids
    assert collator.processor.tokenizer.decode(answer_ids) == obj.answer
    # the navigation row is the row it is alone (same ids, mask and labels, only more left padding)
    width = alone.input_ids.shape[1]
    for name in ("input_ids", "attention_mask", "labels"):
        assert torch.equal(getattr(batch, name)[0, -width:], getattr(alone, name)[0])


def test_too_long_grounding_sample_names_it(parts):
    dataset, collator, store = parts
    grounding = next(dataset[i] for i in range(len(dataset)) if isinstance(dataset[i], GroundingExample))
    short = SapCollator(collator.processor, store, collator.tokens_per_image, max_length=32)
    with pytest.raises(ValueError, match=f"^grounding sample {grounding.sample.instr_id} step "
                                         f"{grounding.sample.step}: .*data.max_length=32"):
        short([grounding])


def _train(run: Path, train: Path, world: Path, tokenizer_dir: Path, batch: int) -> list[dict]:
    cfg = from_dict(TrainConfig, train_config_dict(
        run, train, world / "images", tokenizer_dir, max_steps=STEPS,
        data={"grounding": {"system_prompt": GROUNDING_SYSTEM_PROMPT}, "shuffle": False},
        optim={"lr": 3e-3, "warmup_ratio": 0.0, "schedule": "constant"},
        batch={"effective_batch_size": batch, "per_device_batch_size": batch // 2},
    ))
    train_to_end(cfg)
    return read_metrics(run)


def test_recipe_trains_navigation_and_grounding_samples_alike(tmp_path, world, sap_dir, tokenizer_dir, parts):
    dataset = parts[0]
    total = len(dataset)
    batch = total - total % 2  # every step sees (nearly) every sample: both kinds, the same loss
    records = _train(tmp_path / "mixed", sap_dir, world, tokenizer_dir, batch)
    losses = [m["loss"] for m in records]
    print(f"mixed ({batch} samples a step): losses {losses}")
    assert len(losses) == STEPS and all(math.isfinite(x) for x in losses)
    assert losses[-1] < losses[0]
    assert sum(isinstance(dataset[i], GroundingExample) for i in range(batch)) > 1  # shuffle off: step = first samples

    # grounding samples alone are learned too
    lines = [line for line in (sap_dir / SAMPLES_FILENAME).read_text().splitlines()
             if json.loads(line).get("kind") == "grounding"]
    only = tmp_path / "grounding.jsonl"
    only.write_text("".join(line + "\n" for line in lines))
    records = _train(tmp_path / "grounding", only, world, tokenizer_dir, len(lines) - len(lines) % 2)
    losses = [m["loss"] for m in records]
    print(f"grounding only ({len(lines)} samples): losses {losses}")
    assert all(math.isfinite(x) for x in losses) and losses[-1] < losses[0]


def test_a_grounding_sample_is_the_prompt_the_agent_builds_at_that_stop(world, parts):
    """Training and inference see the same grounding prompt: the env's objects at the sample's stop
    viewpoint, through the agent's own crop rule (largest sighting) and prompt builder."""
    from harness_adapters.builtin.connectivity import Connectivity
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.datasets import get_dataset
    from harness_adapters.observations import from_duet
    from tagavlm_plugin.grounding import build_grounding_prompt, object_crops

    dataset, _, _ = parts
    reverie = get_dataset("reverie")
    connectivity = Connectivity(world)
    items = reverie.load(world, "train", connectivity)
    env = R2RBatchEnv(world, "train", connectivity=connectivity, episodes=items,
                      object_boxes=reverie.object_boxes(world))
    checked = 0
    for i in range(len(dataset)):
        example = dataset[i]
        if not isinstance(example, GroundingExample):
            continue
        item = env.by_instr_id[example.sample.instr_id]
        env.reset([item])
        env.teleport(0, item["path"][-1], 0)
        ob = from_duet(env.observation(0), privileged=False)
        crops = object_crops(ob.objects, ob.viewpoint, item["instr_id"])
        agent_prompt = build_grounding_prompt(item["instruction"], crops, GROUNDING,
                                              normalise=TEST_PROMPT.normalise_instruction)
        assert agent_prompt.text == example.prompt.text
        assert agent_prompt.objects == example.prompt.objects
        checked += 1
    assert checked > 0


def test_decisions_counts_grounding_samples_as_object_decisions(world, sap_dir, tokenizer_dir):
    from harness_adapters.analysis.decisions import probe_decisions
    from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration

    tokenizer = AutoTokenizer.from_pretrained(str(tokenizer_dir))
    config = tiny_config(text={"vocab_size": len(tokenizer), "max_position_embeddings": TINY_MAX_POSITIONS},
                         image_token_id=image_token_id(tokenizer), star_init="normal")
    model = TagaVLMForConditionalGeneration(config).eval()
    store = open_image_store(ImageStoreConfig(kind="views", path=world / "images", ext="png"))
    dataset = SapDataset([sap_dir], TEST_PROMPT, GROUNDING)
    try:
        total = len(dataset)
        grounding = sum(isinstance(dataset[i], GroundingExample) for i in range(total))
    finally:
        dataset.close()
    report = probe_decisions(model, tokenizer, store, [sap_dir], "train", TEST_PROMPT, max_samples=total,
                             modes=("images", "blank", "no_instruction"))
    for mode in ("images", "blank", "no_instruction"):
        counts = report.counts[mode]
        assert counts["object"].n == grounding > 0
        assert counts["stop"].n + counts["move"].n + counts["object"].n == total
    assert "| object |" in report.markdown()
