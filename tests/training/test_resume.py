"""Kill-and-resume: a ``tagavlm train`` run killed (SIGKILL) after a checkpoint and started again
ends with exactly the weights of an uninterrupted run (model, optimizer, scheduler, RNG and data
position all restored), and its metrics log has every step once."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sap_test_helpers import PYTHON, REPO_ROOT, read_metrics, subprocess_env, train_config_dict, write_config
from tagavlm_plugin.config_utils import ConfigError, load_config
from tagavlm_plugin.training.config import TrainConfig
from tagavlm_plugin.training.recipe import SapRecipe

STEPS = 10
SAVE_EVERY = 2
KILL_AFTER = 2
"""Kill as soon as the checkpoint of this step is complete (the run then has 8 steps to go)."""
TIMEOUT_S = 300
POLL_S = 0.02


def _command(config: Path) -> list[str]:
    return [PYTHON, "-m", "harness_adapters.cli", "train", "--config", str(config),  # the `tagavlm` entry point
            "--set", f"max_steps={STEPS}"]


def _run_to_end(config: Path) -> str:
    proc = subprocess.run(_command(config), cwd=REPO_ROOT, env=subprocess_env(), capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"training failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc.stdout + proc.stderr


def _config(tmp_path: Path, name: str, sap_dir, views_dir, tokenizer_dir) -> Path:
    cfg = train_config_dict(
        tmp_path / name, sap_dir, views_dir, tokenizer_dir,
        max_steps=1,  # overridden on the command line (exercises --set)
        model={"preset": "tiny", "tokenizer": str(tokenizer_dir),
               # dropout makes the result depend on the restored RNG state, not only on the weights
               "preset_overrides": {"text": {"max_position_embeddings": 4096, "attention_dropout": 0.2},
                                    "star_init": "normal"}},
        data={"train": [str(sap_dir)], "shuffle": True, "num_workers": 2,  # background collation
              "image_store": {"kind": "views", "path": str(views_dir), "ext": "png"},
              "prompt": {"system_prompt": "Follow the instruction. Answer <node>i</node> or <stop>."},
              "max_length": 4096},
        optim={"lr": 2e-3, "warmup_ratio": 0.2, "schedule": "cosine"},  # lr changes every step
        batch={"effective_batch_size": 4, "per_device_batch_size": 2},
        checkpoint={"output_dir": str(tmp_path / name), "save_every_steps": SAVE_EVERY, "keep_last": 0},
    )
    return write_config(tmp_path / f"{name}.yaml", cfg)


def test_killed_run_resumes_to_the_same_weights(tmp_path, sap_dir, views_dir, tokenizer_dir):
    reference_cfg = _config(tmp_path, "reference", sap_dir, views_dir, tokenizer_dir)
    _run_to_end(reference_cfg)

    killed_cfg = _config(tmp_path, "killed", sap_dir, views_dir, tokenizer_dir)
    run_dir = tmp_path / "killed"
    marker = run_dir / "checkpoints" / f"step_{KILL_AFTER:07d}" / "trainer_state.json"
    proc = subprocess.Popen(_command(killed_cfg), cwd=REPO_ROOT, env=subprocess_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + TIMEOUT_S
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(POLL_S)
    os.kill(proc.pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == -signal.SIGKILL, f"the run ended on its own before the kill:\n{err[-3000:]}"
    assert not (run_dir / "final").exists(), "killed too late: the run had already finished"
    steps_before = sorted(p.name for p in (run_dir / "checkpoints").iterdir())

    log = _run_to_end(killed_cfg)
    assert "resumed from" in log, log[-2000:]
    resumed_at = int(log.split("resumed from")[1].split("at step")[1].split()[0])
    assert resumed_at >= KILL_AFTER and f"step_{resumed_at:07d}" in steps_before

    reference = load_file(str(tmp_path / "reference" / "final" / "model.safetensors"))
    resumed = load_file(str(run_dir / "final" / "model.safetensors"))
    assert set(reference) == set(resumed)
    for name in reference:
        assert torch.equal(reference[name], resumed[name]), f"{name} differs after resume"
    assert [m["step"] for m in read_metrics(run_dir)] == list(range(1, STEPS + 1))
    ref_losses = [m["loss"] for m in read_metrics(tmp_path / "reference")]
    assert [m["loss"] for m in read_metrics(run_dir)] == ref_losses
    expected = [f"step_{s:07d}" for s in range(SAVE_EVERY, STEPS + 1, SAVE_EVERY)]
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == expected  # no *.tmp left

    # Resuming with settings that change the sample order is refused, naming what changed; so is
    # starting over into a folder that holds checkpoints with resume: never.
    for overrides, message in (
        (["batch.effective_batch_size=2"], r"another data order \(effective_batch_size"),
        (["checkpoint.resume=never"], "checkpoint.resume: never, but .* already holds checkpoints"),
    ):
        recipe = SapRecipe(load_config(TrainConfig, killed_cfg, [f"max_steps={STEPS + 1}", *overrides]))
        with pytest.raises(ConfigError, match=message):
            try:
                recipe.setup()
            finally:
                recipe.cleanup()
