"""Every YAML in eval_configs/ opens with the command that uses it and loads against the code.

The first line names the command (``# tagavlm eval --config eval_configs/<file>``, ``# tagavlm
train ...``, ``# tagavlm demo ...`` or ``# accelerate launch --config_file eval_configs/<file> ...``);
the file is then loaded into the dataclass that command uses, so a renamed field or a bad value in
a shipped config fails here, naming the file and the field. ``tagavlm train`` commands quoted in
the comments (the ablation recipes) are loaded with their ``--set`` overrides too.
"""
from __future__ import annotations

import shlex
from pathlib import Path
from types import SimpleNamespace

import pytest

from tagavlm_plugin.config_utils import load_config, read_yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO_ROOT / "eval_configs"
CONFIGS = sorted(CONFIG_DIR.glob("*.yaml"))
COMMANDS = ("tagavlm eval", "tagavlm train", "tagavlm demo", "accelerate launch")


def _first_command(path: Path) -> list[str]:
    first = path.read_text(encoding="utf-8").splitlines()[0]
    assert first.startswith("# "), f"{path.name}: the first line must be a comment with the command that uses it"
    command = first[2:].strip()
    assert command.startswith(COMMANDS), f"{path.name}: first line {command!r} names none of {COMMANDS}"
    return shlex.split(command)


def _flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def _overrides(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, arg in enumerate(argv) if arg == "--set"]


def _quoted_train_commands(path: Path) -> list[list[str]]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines()[1:]:
        text = line.lstrip("# ").strip()
        if line.startswith("#") and text.startswith("tagavlm train "):
            out.append(shlex.split(text))
    return out


def test_there_are_configs_for_every_tagavlm_recipe():
    names = {p.stem for p in CONFIGS}
    for split in ("val_seen", "val_unseen"):
        for size in ("0.5b", "7b"):
            assert f"r2r_{split}_tagavlm_{size}" in names
    for ablation in ("no_star", "images_first", "local_actions", "text_map"):
        assert f"r2r_val_unseen_tagavlm_0.5b_{ablation}" in names


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_config_loads_against_the_code(path: Path):
    argv = _first_command(path)
    rel = f"eval_configs/{path.name}"
    if argv[:2] == ["accelerate", "launch"]:
        assert _flag(argv, "--config_file") == rel, f"{path.name}: the command must use this file"
        assert read_yaml(path), f"{path.name}: empty accelerate config"
        train_config = _flag(argv, "--config")
        assert train_config and (REPO_ROOT / train_config).is_file(), f"{path.name}: {train_config} does not exist"
        return
    assert _flag(argv, "--config") == rel, f"{path.name}: the command must use --config {rel}"
    from tagavlm_plugin.training.config import TrainConfig

    if argv[1] == "eval":
        _check_eval_config(path, _overrides(argv))
    elif argv[1] == "train":
        load_config(TrainConfig, path, _overrides(argv))
    else:
        from harness_adapters.demo.pipeline import DemoConfig

        load_config(DemoConfig, path, _overrides(argv))
    for command in _quoted_train_commands(path):
        load_config(TrainConfig, REPO_ROOT / _flag(command, "--config"), _overrides(command))


def _check_eval_config(path: Path, overrides: list[str]) -> None:
    from harness_adapters.builtin.agents import available_agents, build_agent
    from harness_adapters.builtin.evaluate import EvalConfig

    cfg = load_config(EvalConfig, path, overrides)
    assert cfg.agent in available_agents(), f"{path.name}: agent {cfg.agent!r} is not registered"
    if cfg.agent == "tagavlm":
        # validates agent_options field by field without loading weights
        from harness_adapters.builtin.tagavlm_factory import agent_config_from_eval_config

        agent_cfg = agent_config_from_eval_config(cfg)
        assert agent_cfg.checkpoint is not None, f"{path.name}: agent_options.checkpoint is required"
        assert agent_cfg.image_store.path is not None, f"{path.name}: agent_options.image_store.path is required"
    else:
        build_agent(cfg.agent, cfg, SimpleNamespace(shortest_paths={}))


def test_a_bad_agent_option_is_named(tmp_path):
    from harness_adapters.builtin.evaluate import EvalConfig
    from harness_adapters.builtin.tagavlm_factory import agent_config_from_eval_config
    from tagavlm_plugin.config_utils import ConfigError

    text = (CONFIG_DIR / "r2r_val_unseen_tagavlm_0.5b.yaml").read_text()
    assert "\n  compat: authors\n" in text
    text = text.replace("\n  compat: authors\n", "\n  compat: authors\n  decode: beam\n")
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match="agent_options.decode"):
        agent_config_from_eval_config(load_config(EvalConfig, bad))
