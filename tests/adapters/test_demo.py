"""The embedded demo: config loading and cache keys, and a reduced end-to-end run (a few houses, a
couple of training steps) that writes the whole report, then reruns from the cache."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness_adapters.demo.pipeline import (
    DEFAULT_DEMO_CONFIG,
    MODEL_VARIANTS,
    DemoConfig,
    load_demo_config,
    pick_episodes,
    run_demo,
    torch_threads,
    train_key,
    train_variants,
)
from tagavlm_plugin.config_utils import ConfigError, to_dict

REPO_ROOT = Path(__file__).resolve().parents[2]

REDUCED = [
    "world.seen_houses=2", "world.unseen_houses=1", "world.train_paths_per_house=3",
    "world.val_paths_per_house=2", "world.rooms_per_house=[3, 4]",
    "model.vocab_size=400",
    "model.vision={hidden_size: 16, intermediate_size: 32, num_hidden_layers: 2, num_attention_heads: 2, "
    "image_size: 32, patch_size: 8}",
    "model.text={hidden_size: 32, intermediate_size: 64, num_hidden_layers: 1, num_attention_heads: 2, "
    "num_key_value_heads: 1, max_position_embeddings: 2048}",
    "train.max_steps=2", "train.effective_batch_size=4", "train.per_device_batch_size=4", "train.num_workers=0",
    "eval.max_episodes=4", "eval.plot_episodes=2",
]
"""A demo small enough for CI: 3 houses, 2 optimizer steps per model, 4 evaluation episodes."""


class _World:
    fingerprint = "abc"

    def image_store_config(self, cache_size: int = 0):
        from tagavlm_plugin.image_stores import ImageStoreConfig

        return ImageStoreConfig(kind="views", path=Path("no-images"), cache_size=cache_size)


def test_shipped_preset_equals_the_code_defaults():
    path = REPO_ROOT / DEFAULT_DEMO_CONFIG
    assert path.read_text().splitlines()[0] == f"# tagavlm demo --config {DEFAULT_DEMO_CONFIG.as_posix()}"
    assert to_dict(load_demo_config(path)) == to_dict(DemoConfig())


def test_an_override_keeps_the_other_preset_fields_of_its_section(tmp_path):
    default = DemoConfig()
    cfg = load_demo_config(None, ["world.seen_houses=3", "train.lr=0.5"], cache_dir=tmp_path / "c")
    assert cfg.world.seen_houses == 3 and cfg.train.lr == 0.5
    assert cfg.world.unseen_houses == default.world.unseen_houses
    assert cfg.world.path_nodes == default.world.path_nodes
    assert cfg.train.max_steps == default.train.max_steps
    assert cfg.resolved_cache_dir() == tmp_path / "c"
    partial = tmp_path / "partial.yaml"
    partial.write_text("# tagavlm demo --config partial.yaml\nworld:\n  seen_houses: 5\n")
    assert load_demo_config(partial).world.unseen_houses == default.world.unseen_houses


def test_bad_demo_fields_are_named():
    with pytest.raises(ConfigError, match="train.max_step"):
        load_demo_config(None, ["train.max_step=3"])
    with pytest.raises(ConfigError, match="eval.baselines"):
        load_demo_config(None, ["eval.baselines=[oracle]"])
    with pytest.raises(ConfigError, match="model.text.vocab_size"):
        load_demo_config(None, ["model.text={vocab_size: 10}"])
    with pytest.raises(ConfigError, match="world"):
        load_demo_config(None, ["world.path_nodes=[1, 1]"])


def test_train_cache_key_follows_what_changes_the_weights():
    base = DemoConfig()
    tok = Path("tok/0123")
    key = train_key(base, "tagavlm", _World(), tok)
    assert key == train_key(DemoConfig(), "tagavlm", _World(), tok)
    assert key != train_key(base, "tagavlm_no_star", _World(), tok)
    assert key != train_key(load_demo_config(None, ["train.lr=0.5"]), "tagavlm", _World(), tok)
    assert key != train_key(base, "tagavlm", _World(), Path("tok/other"))
    # evaluation and output settings, and where the training runs, do not retrain
    assert key == train_key(load_demo_config(None, ["eval.max_episodes=3", "output_dir=/x"]), "tagavlm", _World(), tok)
    assert key == train_key(load_demo_config(None, ["train.parallel=false"]), "tagavlm", _World(), tok)


def test_training_threads_are_a_field_of_the_cache_key():
    base = DemoConfig()
    assert base.train.threads == 1
    tok = Path("tok/0123")
    assert train_key(base, "tagavlm", _World(), tok) != train_key(
        load_demo_config(None, ["train.threads=2"]), "tagavlm", _World(), tok)
    with pytest.raises(ConfigError, match="train.threads"):
        load_demo_config(None, ["train.threads=0"])


def test_the_weights_do_not_depend_on_parallel_training_or_the_callers_threads(tmp_path, monkeypatch):
    """Bit-reproducibility: in parallel (one spawned process per variant) or in turn inside a process
    whose torch runs 2 threads, the checkpoints are the same bytes; a different ``train.threads``
    changes them (the reason the count is fixed instead of following the cores)."""
    import torch

    import harness_adapters.demo.pipeline as demo

    monkeypatch.setattr(demo, "usable_cores", lambda: 2)
    cache = tmp_path / "cache"

    def weights(*overrides: str) -> dict[str, bytes]:
        cfg = load_demo_config(None, [*REDUCED, "train.max_steps=3", *overrides], cache_dir=cache)
        world = demo.ensure_world_cached(cfg, cache)
        sap, _ = demo.ensure_sap_samples(world, cache)
        tokenizer, _ = demo.ensure_tokenizer(cfg, world, sap, cache)
        trained = train_variants(cfg, list(MODEL_VARIANTS), world, sap, tokenizer, cache, retrain=True,
                                 log=lambda message: None, poll_s=0.5)
        return {v: (final / "model.safetensors").read_bytes() for v, (final, _, _) in trained.items()}

    with torch_threads(2):
        parallel = weights("train.parallel=true")
        in_turn = weights("train.parallel=false")
        assert torch.get_num_threads() == 2  # restored after training
        two_threads = weights("train.parallel=false", "train.threads=2")
    for variant in MODEL_VARIANTS:
        assert parallel[variant] == in_turn[variant], variant
        assert two_threads[variant] != in_turn[variant], variant


def test_pick_episodes_mixes_successes_failures_and_backtracking(tmp_path):
    lines = [
        {"instr_id": "1_0", "trajectory": [["a"], ["b"]], "metrics": {"success": 1.0}},
        {"instr_id": "2_0", "trajectory": [["a"], ["b"], ["a"]], "metrics": {"success": 0.0}},
        {"instr_id": "3_0", "trajectory": [["a"], ["b"], ["a", "c"]], "metrics": {"success": 1.0}},
        {"instr_id": "4_0", "trajectory": [["a"]], "metrics": {"success": 0.0}},
    ]
    path = tmp_path / "results.jsonl"
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    assert pick_episodes(path, 3) == ["3_0", "2_0", "1_0"]
    assert pick_episodes(path, 10) == ["3_0", "2_0", "1_0", "4_0"]
    assert pick_episodes(path, 0) == []


def test_reduced_demo_end_to_end_then_from_cache(tmp_path):
    from tests.adapters.test_plotting import assert_not_blank

    pytest.importorskip("matplotlib")
    cfg = load_demo_config(None, REDUCED, cache_dir=tmp_path / "cache", output_dir=tmp_path / "out")
    first = run_demo(cfg, log=lambda message: None)

    agents = [*MODEL_VARIANTS, "random", "stop", "shortest"]
    assert list(first.metrics) == agents
    assert first.metrics["shortest"]["sr"] == 100.0 and first.metrics["stop"]["lengths"] == 0.0
    for agent in agents:
        assert first.metrics[agent]["episodes"] == 4
    lines = first.table_markdown.splitlines()
    assert [line.split("|")[1].strip() for line in lines[2:]] == agents
    header = [c.strip() for c in lines[0].split("|")[2:-1]]
    assert header[header.index("SR") + 1] == "ΔSR vs random [95% CI]"
    assert header[header.index("SPL") + 1] == "ΔSPL vs random [95% CI]"
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in lines[2:]}
    assert cells["random"][header.index("SR") + 1] == "—"
    gap = first.metrics["shortest"]["sr"] - first.metrics["random"]["sr"]
    assert cells["shortest"][header.index("SR") + 1].startswith(f"{gap:+.2f} [")
    assert not any(first.cached.values()), first.cached

    report = first.report
    saved = json.loads(report.metrics_json.read_text())
    assert set(saved["table"]) == set(agents) and saved["run"]["world_fingerprint"]
    assert "| tagavlm " in report.table_md.read_text() and "ΔSPL vs random" in report.table_md.read_text()
    assert set(saved["run"]["paired"]["paired"]) == set(agents) - {"random"}
    import torch

    build = saved["run"]["build"]  # what fixes the weights, in the report (README: "The demo")
    assert build["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and build["torch"] == torch.__version__
    assert f"CPU capability {build['cpu_capability']}" in report.html.read_text()
    assert_not_blank(report.bars_png, (400, 300))
    assert len(report.episode_pngs) == 2
    for png in report.episode_pngs:
        assert_not_blank(png, (600, 600))
    page = report.html.read_text()
    assert all(f'src="episodes/{p.name}"' in page for p in report.episode_pngs)
    for variant in MODEL_VARIANTS:
        assert (first.checkpoints[variant] / "config.json").is_file()

    second = run_demo(cfg, log=lambda message: None)
    assert all(second.cached.values()), second.cached
    assert second.checkpoints == first.checkpoints
    for agent in agents:  # evaluation is deterministic, so the cached models score the same
        assert second.metrics[agent]["sr"] == first.metrics[agent]["sr"]
        assert second.metrics[agent]["nDTW"] == pytest.approx(first.metrics[agent]["nDTW"])


def test_variants_train_one_after_the_other_when_parallel_is_off(tmp_path):
    cfg = load_demo_config(None, [*REDUCED, "train.parallel=false", "eval.plot_episodes=0"],
                           cache_dir=tmp_path / "cache", output_dir=tmp_path / "out")
    messages: list[str] = []
    result = run_demo(cfg, log=messages.append)
    assert not any("at the same time" in m for m in messages)
    world_lines = [m for m in messages if m.startswith("world: house ")]  # progress while the houses render
    assert world_lines and world_lines[-1].startswith("world: house 3/3"), messages
    assert [m for m in messages if m.startswith("train: ")] == [
        f"train: {v}, 2 steps of 4 samples" for v in MODEL_VARIANTS]
    for variant in MODEL_VARIANTS:
        assert (result.checkpoints[variant] / "config.json").is_file()
        assert result.timings[f"train_{variant}"] > 0


def test_a_variant_that_fails_in_its_process_is_named_after_the_others_finish(tmp_path, monkeypatch):
    import harness_adapters.demo.pipeline as demo

    monkeypatch.setattr(demo, "usable_cores", lambda: 2)
    cfg = load_demo_config(None, REDUCED, cache_dir=tmp_path / "cache")
    messages: list[str] = []
    # no tokenizer folder: both children fail in setup, each reported with its variant
    with pytest.raises(RuntimeError, match=r"training failed \(tagavlm: model.tokenizer: folder not found: .*; "
                                           r"tagavlm_no_star: model.tokenizer: folder not found"):
        train_variants(cfg, list(MODEL_VARIANTS), _World(), tmp_path / "sap", tmp_path / "tok", tmp_path / "cache",
                       log=messages.append, poll_s=0.5)
    assert any("at the same time (2 processes x 1 thread)" in m for m in messages)
    assert sum("failed" in m for m in messages) == 2
