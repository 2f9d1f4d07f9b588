"""The training recipe: shipped configs, validation of the batch arithmetic, schedule, frozen
parts, and the done-when test: overfit a tiny model, save, load it into the agent, and check the
agent walks the labelled actions in the built-in harness."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from harness_adapters.builtin.env import R2RBatchEnv
from harness_adapters.builtin.runner import run_episodes
from harness_adapters.cli.train import make_validation_callback
from sap_test_helpers import TEST_PROMPT, one_thread, read_metrics, train_config_dict, train_to_end
from tagavlm_plugin.agent import TagaVLMAgent, TagaVLMAgentConfig
from tagavlm_plugin.config_utils import ConfigError, from_dict, load_config
from tagavlm_plugin.image_stores import ImageStoreConfig
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config
from tagavlm_plugin.training.config import DEFAULT_TRAINABLE, TrainConfig
from tagavlm_plugin.training.dataset import SapDataset
from tagavlm_plugin.training.recipe import (
    FINAL_DIRNAME,
    SapRecipe,
    apply_trainable,
    lr_multiplier,
    parameter_part,
)
from tagavlm_plugin.training.samples import iter_samples

REPO_ROOT = Path(__file__).resolve().parents[2]
STAGE_CONFIGS = {"train_stage1_r2r_aug.yaml": 12_500, "train_stage2_r2r.yaml": 5_000}
OVERFIT_STEPS = 40
OVERFIT_LOSS = 0.05
"""'Near zero': the mean answer-token cross-entropy of the last step (chance is log(vocab) = 6)."""


@pytest.mark.parametrize("name", sorted(STAGE_CONFIGS))
def test_shipped_stage_configs_load_and_match_the_paper(name):
    path = REPO_ROOT / "eval_configs" / name
    assert path.read_text().startswith("# tagavlm train --config eval_configs/" + name)
    cfg = load_config(TrainConfig, path)
    assert cfg.max_steps == STAGE_CONFIGS[name]
    assert cfg.optim.lr == 1e-5 and cfg.optim.schedule == "cosine" and cfg.warmup_steps > 0
    assert cfg.batch.effective_batch_size == 16
    assert cfg.resolve_accumulation(8) * 8 * cfg.batch.per_device_batch_size == 16
    assert "vision_tower" not in cfg.model.trainable and set(cfg.model.trainable) == set(DEFAULT_TRAINABLE)
    if name == "train_stage2_r2r.yaml":  # stage 2 starts from stage 1's result
        stage1 = load_config(TrainConfig, REPO_ROOT / "eval_configs" / "train_stage1_r2r_aug.yaml")
        assert cfg.model.init_from == stage1.checkpoint.output_dir / FINAL_DIRNAME


def _minimal(**sections) -> dict:
    return {"data": {"train": ["x"]}, **sections}


def test_batch_arithmetic_and_bad_values_name_the_field():
    cfg = from_dict(TrainConfig, _minimal(batch={"effective_batch_size": 16, "per_device_batch_size": 2}))
    assert cfg.resolve_accumulation(1) == 8 and cfg.resolve_accumulation(8) == 1
    with pytest.raises(ConfigError, match=r"batch.effective_batch_size: 16 is not divisible .* world size \(3\)"):
        cfg.resolve_accumulation(3)
    fixed = from_dict(TrainConfig, _minimal(batch={"per_device_batch_size": 2, "gradient_accumulation_steps": 4}))
    with pytest.raises(ConfigError, match=r"batch.gradient_accumulation_steps: .* world size 4 = 32, "
                                          r"but batch.effective_batch_size is 16"):
        fixed.resolve_accumulation(4)
    assert fixed.resolve_accumulation(2) == 4
    cases = [
        (_minimal(optim={"lr": 0}), "optim.lr"),
        (_minimal(model={"preset": "tiny", "trainable": ["llm", "eyes"]}), "model.trainable: unknown part 'eyes'"),
        (_minimal(model={"preset": "tiny", "init_from": "ckpt"}), "exactly one of model.init_from"),
        (_minimal(optim={"warmup_ratio": 1.5}), "optim.warmup_ratio"),
        (_minimal(distributed={"strategy": "zero3"}), "distributed.strategy"),
        (_minimal(checkpoint={"resume": "sometimes"}), "checkpoint.resume"),
        ({"data": {"train": []}}, "data.train"),
        (_minimal(batch={"per_device": 2}), "unknown config key batch.per_device"),
    ]
    for data, message in cases:
        with pytest.raises(ConfigError, match=message):
            from_dict(TrainConfig, data)


def test_warmup_then_cosine_schedule():
    values = [lr_multiplier(s, 10, 110, "cosine", 0.1) for s in range(110)]
    assert values[0] == pytest.approx(0.1) and values[9] == pytest.approx(1.0)  # linear warm-up
    assert values[10] == pytest.approx(1.0)
    assert values[60] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert all(a >= b for a, b in zip(values[10:], values[11:]))  # monotone decay
    assert lr_multiplier(110, 10, 110, "cosine", 0.1) == pytest.approx(0.1)
    assert lr_multiplier(50, 0, 100, "constant", 0.0) == 1.0


def test_trainable_parts_freeze_siglip_and_cover_every_parameter():
    model = TagaVLMForConditionalGeneration(tiny_config(star_init="normal"))
    counts = apply_trainable(model, DEFAULT_TRAINABLE)
    assert set(counts) == set(DEFAULT_TRAINABLE)
    for name, param in model.named_parameters():
        part = parameter_part(name)
        softmax_invariant = name.endswith(".star_proj.bias")  # never gets a gradient: frozen
        assert param.requires_grad == (part != "vision_tower" and not softmax_invariant), name
    star = [n for n, p in model.named_parameters() if parameter_part(n) == "star" and p.requires_grad]
    assert len(star) == model.config.text_config.num_hidden_layers  # one STAR weight per layer
    only_star = apply_trainable(model, ["star"])
    assert set(only_star) == {"star"}
    with pytest.raises(ValueError, match="belongs to no known part"):
        parameter_part("something.else")


def test_overfit_then_the_agent_walks_the_labelled_actions(tmp_path, sap_dir, views_dir, tokenizer_dir, data_dir):
    samples = list(iter_samples(sap_dir))
    cfg = from_dict(TrainConfig, train_config_dict(
        tmp_path / "run", sap_dir, views_dir, tokenizer_dir,
        max_steps=OVERFIT_STEPS,
        optim={"lr": 5e-3, "warmup_ratio": 0.1, "schedule": "cosine"},
        batch={"effective_batch_size": len(samples), "per_device_batch_size": len(samples) // 2},
        checkpoint={"output_dir": str(tmp_path / "run"), "save_every_steps": 0},
        logging={"log_every_steps": 10, "progress_bar": False},
        # validation through the built-in harness, injected by the CLI layer (train split: the
        # first episodes are exactly the instructions trained on, whose images the fixture has)
        validation={"every_steps": 20, "split": "train", "max_episodes": 2, "data_dir": str(data_dir)},
    ))
    recipe = SapRecipe(cfg, validate=make_validation_callback(cfg, None))
    with one_thread():
        try:
            recipe.setup()
            assert recipe.plan.accumulation_steps == 2
            frozen = {n: p.detach().clone() for n, p in recipe.model.named_parameters() if not p.requires_grad}
            assert frozen and all(parameter_part(n) == "vision_tower" or n.endswith(".star_proj.bias") for n in frozen)
            recipe.train()
            after = dict(recipe.model.named_parameters())
            assert all(torch.equal(frozen[n], after[n]) for n in frozen)  # SigLIP untouched
        finally:
            recipe.cleanup()
    records = read_metrics(tmp_path / "run")
    metrics = [m for m in records if "loss" in m]
    validations = [m for m in records if "validation" in m]
    assert [m["step"] for m in metrics] == [10, 20, 30, 40]
    assert [m["step"] for m in validations] == [20, 40]
    assert validations[-1]["validation"]["episodes"] == 2 and validations[-1]["validation"]["sr"] == 100.0
    assert metrics[-1]["loss"] < OVERFIT_LOSS < metrics[0]["loss"]
    assert all(m["samples_per_s"] > 0 and m["lr"] >= 0 for m in metrics)

    # Load the saved checkpoint the way an evaluation does, and navigate with it.
    agent = TagaVLMAgent.from_config(TagaVLMAgentConfig(
        checkpoint=tmp_path / "run" / FINAL_DIRNAME, prompt=TEST_PROMPT,
        image_store=ImageStoreConfig(kind="views", path=views_dir, ext="png"), batch_size=2))
    env = R2RBatchEnv(data_dir, "train", batch_size=2)
    instr_ids = sorted({s.instr_id for s in samples})
    results = run_episodes(env, agent, [env.by_instr_id[i] for i in instr_ids])
    dataset = SapDataset([sap_dir], TEST_PROMPT)
    labels = {(s.instr_id, s.step): dataset[k].answer for k, s in enumerate(samples)}
    for result in results:
        gt = env.by_instr_id[result.instr_id]["path"]
        walked = [vp for hop in result.trajectory for vp in hop]
        assert walked == gt, f"{result.instr_id}: walked {walked}, labels say {gt}"
        assert not result.forced_stop and result.decisions == len(gt)
        for step, scores in enumerate(result.scores):
            best = max(scores, key=scores.get)
            label = labels[(result.instr_id, step)]
            expected = "stop" if label.startswith("<stop>") else gt[step + 1]
            assert best == expected and scores[best] > 0.5

    # Stage 2 starts from this checkpoint: its first step already sees the overfit loss.
    stage2 = from_dict(TrainConfig, train_config_dict(
        tmp_path / "stage2", sap_dir, views_dir, tokenizer_dir, max_steps=1,
        model={"init_from": str(tmp_path / "run" / FINAL_DIRNAME), "preset": None, "preset_overrides": {},
               "tokenizer": None},
        optim={"lr": 1e-6, "warmup_ratio": 0.0, "schedule": "constant"},
        batch={"effective_batch_size": len(samples), "per_device_batch_size": len(samples)},
    ))
    train_to_end(stage2)
    assert read_metrics(tmp_path / "stage2")[0]["loss"] < OVERFIT_LOSS


def test_checkpoint_overrides_turn_star_off_for_the_ablation(tmp_path, sap_dir, views_dir, tokenizer_dir):
    base = tmp_path / "base"
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(tokenizer_dir))
    model = TagaVLMForConditionalGeneration(tiny_config(
        text={"vocab_size": len(tokenizer), "max_position_embeddings": 4096},
        image_token_id=tokenizer.convert_tokens_to_ids("<image>"), star_init="normal"))
    model.save_pretrained(str(base))
    tokenizer.save_pretrained(str(base))
    cfg = from_dict(TrainConfig, train_config_dict(
        tmp_path / "run", sap_dir, views_dir, tokenizer_dir, max_steps=1,
        model={"init_from": str(base), "preset": None, "preset_overrides": {}, "tokenizer": None,
               "checkpoint_overrides": {"star_enabled": False},
               "trainable": ["projector", "image_newline", "llm"]},
    ))
    recipe = SapRecipe(cfg)
    with one_thread():
        try:
            recipe.setup()
            assert not any(".star_proj." in n for n, _ in recipe.model.named_parameters())
            recipe.train()
        finally:
            recipe.cleanup()
    final = TagaVLMForConditionalGeneration.from_pretrained(str(tmp_path / "run" / FINAL_DIRNAME))
    assert not final.config.star_enabled
    bad = train_config_dict(tmp_path / "bad", sap_dir, views_dir, tokenizer_dir,
                            model={"init_from": str(base), "preset": None, "preset_overrides": {},
                                   "tokenizer": None, "checkpoint_overrides": {"stars": 1}})
    recipe = SapRecipe(from_dict(TrainConfig, bad))
    with pytest.raises(ConfigError, match="model.checkpoint_overrides.stars"):
        try:
            recipe.setup()
        finally:
            recipe.cleanup()


@pytest.mark.parametrize("strategy, message", [
    ("fsdp", "distributed.strategy: fsdp was asked for but accelerate runs NO"),
    ("deepspeed_zero2", "distributed.strategy: deepspeed_zero2 needs the deepspeed package"),
])
def test_an_engine_that_cannot_run_here_is_refused_not_replaced(tmp_path, sap_dir, views_dir, tokenizer_dir,
                                                                strategy, message):
    """FSDP on a CPU-only machine (accelerate would silently run plain DDP) and ZeRO-2 without the
    deepspeed package stop in setup, naming the field."""
    try:
        import deepspeed  # noqa: F401
        if strategy == "deepspeed_zero2":
            pytest.skip("deepspeed is installed here; the missing-package error cannot be shown")
    except ImportError:
        pass
    if strategy == "fsdp" and torch.accelerator.is_available():
        pytest.skip("an accelerator is present: FSDP can run")
    cfg = from_dict(TrainConfig, train_config_dict(tmp_path / "run", sap_dir, views_dir, tokenizer_dir,
                                                   distributed={"strategy": strategy, "mixed_precision": "no"}))
    recipe = SapRecipe(cfg)
    with pytest.raises(ConfigError, match=message):
        try:
            recipe.setup()
        finally:
            recipe.cleanup()
