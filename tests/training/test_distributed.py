"""Two CPU processes (gloo) under torchrun end with identical weights, equal to one process with
the same effective batch: the loss normalisation and the global batch plan make the split of an
optimizer step over processes and micro-batches invisible to the optimizer."""
from __future__ import annotations

import subprocess
from pathlib import Path

import torch
from safetensors.torch import load_file

from sap_test_helpers import PYTHON, REPO_ROOT, subprocess_env, train_config_dict, write_config

WORKER = Path(__file__).resolve().parent / "dist_worker.py"
STEPS = 3
EFFECTIVE_BATCH = 4
TIMEOUT_S = 300
WEIGHT_ATOL = 1e-6
"""Summation order differs between the splits; Adam maps that to far below 1e-6 at lr 1e-4."""


def _run(cmd: list[str]) -> str:
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc.stdout


def test_two_gloo_ranks_match_each_other_and_a_single_process(tmp_path, sap_dir, views_dir, tokenizer_dir):
    common = dict(max_steps=STEPS, optim={"lr": 1e-4, "warmup_ratio": 0.0, "schedule": "constant"})
    single_cfg = train_config_dict(tmp_path / "single", sap_dir, views_dir, tokenizer_dir, **common,
                                   batch={"effective_batch_size": EFFECTIVE_BATCH, "per_device_batch_size": 1},
                                   distributed={"strategy": "single", "mixed_precision": "no"})
    ddp_cfg = train_config_dict(tmp_path / "ddp", sap_dir, views_dir, tokenizer_dir, **common,
                                batch={"effective_batch_size": EFFECTIVE_BATCH, "per_device_batch_size": 1},
                                distributed={"strategy": "ddp", "mixed_precision": "no"})
    single_yaml = write_config(tmp_path / "single.yaml", single_cfg)
    single_out = _run([PYTHON, str(WORKER), str(single_yaml), str(tmp_path / "w1")])
    ddp_out = _run([PYTHON, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(WORKER),
                    str(write_config(tmp_path / "ddp.yaml", ddp_cfg)), str(tmp_path / "w2")])
    assert "rank 0/1: accumulation 4" in single_out
    assert "rank 0/2: accumulation 2" in ddp_out and "rank 1/2: accumulation 2" in ddp_out

    single = load_file(str(tmp_path / "w1" / "rank0.safetensors"))
    rank0 = load_file(str(tmp_path / "w2" / "rank0.safetensors"))
    rank1 = load_file(str(tmp_path / "w2" / "rank1.safetensors"))
    assert set(single) == set(rank0) == set(rank1)
    for name in single:
        assert torch.equal(rank0[name], rank1[name]), f"ranks disagree on {name}"
        torch.testing.assert_close(rank0[name], single[name], rtol=0, atol=WEIGHT_ATOL, msg=f"{name} differs")
    moved = [n for n in single if ".star_proj." in n or "multi_modal_projector" in n]
    initial_changed = any(not torch.equal(single[n], torch.zeros_like(single[n])) for n in moved)
    assert initial_changed  # training did update the STAR/projector weights

    # The checkpoint the main process saved holds the same weights as the ranks.
    saved = load_file(str(tmp_path / "ddp" / "final" / "model.safetensors"))
    for name, value in saved.items():
        torch.testing.assert_close(value, rank0[name], rtol=0, atol=0)
