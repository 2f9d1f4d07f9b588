"""Helpers shared by the training tests (imported by ``conftest.py`` and the test files).

Prompts use a one-line system prompt so a tiny model trains in seconds on two shared CPU cores,
and subprocess runs get one intra-op thread each (thread oversubscription on a loaded 2-core
machine slows small matmuls by 10x).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

import yaml

from harness_adapters.demo.pipeline import torch_threads
from tagavlm_plugin.prompt import PromptConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
SHORT_SYSTEM_PROMPT = "Follow the instruction. Answer <node>i</node> or <stop>."
"""Keeps tiny-model prompts short; the prompt structure (INP user turn) is unchanged."""
TEST_PROMPT = PromptConfig(system_prompt=SHORT_SYSTEM_PROMPT)
VIEW_IMAGE_SIZE = (8, 6)
"""Width, height of the fake discrete views (the tiny model resizes to 56 px anyway)."""
TINY_VOCAB = 400
TINY_MAX_POSITIONS = 4096
SAP_INSTRUCTIONS = 2
"""Instructions in the shared SAP fixture (two short R2R paths: about a dozen samples)."""
PYTHON = sys.executable


def colour_of(*key: Any) -> tuple[int, int, int]:
    digest = hashlib.sha256(repr(key).encode("utf-8")).digest()
    return digest[0], digest[1], digest[2]


def train_config_dict(output_dir: Path, sap_dir: Path, views_dir: Path, tokenizer_dir: Path, **sections: Any) -> dict:
    """A TrainConfig mapping for the tiny model; ``sections`` update top-level keys / sections."""
    cfg: dict[str, Any] = {
        "max_steps": 4,
        "seed": 0,
        "model": {
            "preset": "tiny",
            "tokenizer": str(tokenizer_dir),
            "preset_overrides": {"text": {"max_position_embeddings": TINY_MAX_POSITIONS}, "star_init": "normal"},
        },
        "data": {
            "train": [str(sap_dir)],
            "image_store": {"kind": "views", "path": str(views_dir), "ext": "png"},
            "prompt": {"system_prompt": SHORT_SYSTEM_PROMPT},
            "max_length": TINY_MAX_POSITIONS,
        },
        "optim": {"lr": 1e-3, "warmup_ratio": 0.0, "schedule": "constant"},
        "batch": {"effective_batch_size": 4, "per_device_batch_size": 1},
        "distributed": {"strategy": "auto", "mixed_precision": "no"},
        "checkpoint": {"output_dir": str(output_dir), "save_every_steps": 0, "keep_last": 0},
        "logging": {"log_every_steps": 1, "progress_bar": False},
    }
    for key, value in sections.items():
        if isinstance(value, dict) and isinstance(cfg.get(key), dict):
            cfg[key] = {**cfg[key], **value}
        else:
            cfg[key] = value
    return cfg


def write_config(path: Path, cfg: dict) -> Path:
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def subprocess_env() -> dict[str, str]:
    """Environment for training subprocesses: repo importable, one thread, no GPU, quiet."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env["CUDA_VISIBLE_DEVICES"] = ""
    env["TOKENIZERS_PARALLELISM"] = "false"
    env.pop("ACCELERATE_USE_FSDP", None)
    env.pop("ACCELERATE_USE_DEEPSPEED", None)
    return env



def one_thread() -> contextlib.AbstractContextManager[None]:
    """Run a block with one intra-op thread (restored afterwards)."""
    return torch_threads(1)


def train_to_end(cfg: Any, image_store: Any = None) -> None:
    """Set up, train and clean up a ``SapRecipe`` for ``cfg`` (a ``TrainConfig``) on one thread."""
    from tagavlm_plugin.training.recipe import SapRecipe

    recipe = SapRecipe(cfg, image_store=image_store)
    with one_thread():
        try:
            recipe.setup()
            recipe.train()
        finally:
            recipe.cleanup()


def read_metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
