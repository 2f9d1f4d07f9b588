"""Sharded ``tagavlm eval`` (issue 19 §1): 2 gloo processes on CPU write the bytes 1 process writes.

Both a baseline on a real split and the tiny TagaVLM on the synthetic world; a rank killed
mid-run leaves the other's records, and a 1-process rerun completes with identical files.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness_adapters.builtin.sharding import estimated_decisions, shard_items
from tests.adapters.builtin_world import write_world
from tests.adapters.test_builtin_eval import DELAY_S, SLOW_AGENT

REPO_ROOT = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).resolve().parent / "sharded_worker.py"
RANKS = 2
TIMEOUT_S = 400
OUTPUTS = ("results.jsonl", "metrics.json")
REAL_EPISODES = 40
KILL_AFTER_LINES = 3


def _env(pid_dir: Path | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env["CUDA_VISIBLE_DEVICES"] = ""
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    if pid_dir is not None:
        env["TAGAVLM_TEST_PID_DIR"] = str(pid_dir)
    return env


def _cmd(ranks: int, argv: list[str]) -> list[str]:
    if ranks == 1:
        return [sys.executable, str(WORKER), *argv]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks),
            str(WORKER), *argv]


def _run(ranks: int, argv: list[str]) -> subprocess.CompletedProcess:
    proc = subprocess.run(_cmd(ranks, argv), cwd=REPO_ROOT, env=_env(), capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"{ranks} process(es) failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc


def _same_outputs(a: Path, b: Path, split: str) -> None:
    for name in (*OUTPUTS, f"submit_{split}.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name} differs"
    assert not list(b.glob("results.rank*.jsonl")), "rank files left behind"


def test_shards_are_deterministic_balanced_and_keep_scans_together():
    items = [{"instr_id": f"{k}_0", "scan": f"s{k % 5}", "path": ["a"] * (2 + k % 4), "instruction": "go"}
             for k in range(200)]
    shards = shard_items(items, 4)
    assert shards == shard_items(list(items), 4)
    assert sorted(i["instr_id"] for s in shards for i in s) == sorted(i["instr_id"] for i in items)
    loads = [sum(estimated_decisions(i) for i in s) for s in shards]
    assert max(loads) - min(loads) <= 2 * max(estimated_decisions(i) for i in items)  # by decisions, not count
    scans_per_shard = [len({i["scan"] for i in s}) for s in shards]
    assert sum(scans_per_shard) <= 5 + 3  # at most world_size - 1 scans are cut
    test_items = [{"instr_id": f"{k}_0", "scan": "s", "path": ["a"], "instruction": "go " * (5 * (1 + k % 3))}
                  for k in range(30)]
    assert [estimated_decisions(i) for i in test_items[:3]] == [1.0, 2.0, 3.0]  # no ground truth: words


def test_two_gloo_ranks_random_agent_on_real_split(data_dir, tmp_path):
    argv = ["eval", "--agent", "random", "--split", "val_unseen", "--data-dir", str(data_dir), "--no-progress",
            "--set", f"max_episodes={REAL_EPISODES}", "--set", "batch_size=4"]
    _run(1, [*argv, "--output", str(tmp_path / "one")])
    two = _run(RANKS, [*argv, "--output", str(tmp_path / "two")])
    _same_outputs(tmp_path / "one", tmp_path / "two", "val_unseen")
    assert two.stdout.count("wrote ") == 1  # only rank 0 reports
    # A folder written by 2 processes is resumed (nothing left to do) by 1.
    again = _run(1, [*argv, "--output", str(tmp_path / "two")])
    assert "episodes 40" in again.stdout
    _same_outputs(tmp_path / "one", tmp_path / "two", "val_unseen")


def test_two_gloo_ranks_tiny_tagavlm_on_synthetic_world(tmp_path):
    torch = pytest.importorskip("torch")
    from harness_adapters.synthetic.world import WorldConfig, generate_world
    from tagavlm_plugin.config_utils import to_dict
    from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
    from tagavlm_plugin.presets import tiny_config, tiny_tokenizer

    world = generate_world(tmp_path / "world", WorldConfig(seen_houses=1, unseen_houses=2, train_paths_per_house=1,
                                                           val_paths_per_house=2))
    checkpoint = tmp_path / "ckpt"
    torch.manual_seed(0)
    TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).save_pretrained(checkpoint)
    tiny_tokenizer().save_pretrained(checkpoint)
    config = tmp_path / "eval.yaml"
    config.write_text(json.dumps({
        "agent": "tagavlm", "split": "val_unseen", "data_dir": str(world.root), "batch_size": 2, "max_decisions": 4,
        "progress": False,
        "agent_options": {"checkpoint": str(checkpoint), "image_store": to_dict(world.image_store_config()),
                          "device": "cpu"},
    }))
    _run(1, ["eval", "--config", str(config), "--output", str(tmp_path / "one")])
    _run(RANKS, ["eval", "--config", str(config), "--output", str(tmp_path / "two")])
    _same_outputs(tmp_path / "one", tmp_path / "two", "val_unseen")


def test_killed_rank_leaves_the_others_records_and_one_process_finishes(tmp_path):
    world = write_world(tmp_path / "data", n_paths=10)
    argv = ["eval", "--agent", SLOW_AGENT, "--split", "val_tiny", "--data-dir", str(world), "--no-progress",
            "--set", "batch_size=1", "--set", f"agent_options.delay_s={DELAY_S}"]
    _run(1, [*argv, "--output", str(tmp_path / "reference")])
    out = tmp_path / "killed"
    pids = tmp_path / "pids"
    pids.mkdir()
    proc = subprocess.Popen(_cmd(RANKS, [*argv, "--output", str(out)]), cwd=REPO_ROOT, env=_env(pids),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        rank1 = out / "results.rank1.jsonl"
        while not (rank1.is_file() and rank1.read_text().count("\n") >= KILL_AFTER_LINES):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the sharded run ended before the kill: {proc.communicate()[1].decode()[-3000:]}")
            time.sleep(0.01)
        os.kill(int((pids / "rank1.pid").read_text()), signal.SIGKILL)
        proc.wait(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0
    assert (out / "results.rank0.jsonl").read_text().count("\n") >= 1  # the surviving rank's records are kept
    assert not (out / "metrics.json").exists()
    _run(1, [*argv, "--output", str(out)])
    _same_outputs(tmp_path / "reference", out, "val_tiny")
