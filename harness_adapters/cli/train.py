"""The ``tagavlm train`` subcommand (registered by ``harness_adapters.cli``).

    tagavlm train --config eval_configs/train_stage2_r2r.yaml [--set optim.lr=2e-5 ...]
    accelerate launch --config_file eval_configs/accelerate_fsdp.yaml -m harness_adapters.cli train --config ...
    torchrun --nproc_per_node 8 -m harness_adapters.cli train --config ...

``train`` is the torchtune-style recipe of ``tagavlm_plugin.training.recipe``; this layer adds what
only a harness can give it: periodic validation through the built-in R2R harness (injected as a
callback, so ``tagavlm_plugin`` never imports ``harness_adapters``). Launchers run the ``tagavlm``
CLI as ``-m harness_adapters.cli``; errors are left to its single handler (``tagavlm train: error:
...``, exit 2).
"""
from __future__ import annotations

import argparse
from pathlib import Path


def add_train_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm train``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "train",
        help="SAP training recipe (single process, or under accelerate launch / torchrun)",
        description="Train TagaVLM on SAP samples: full fine-tune of projector + LLM + STAR with the "
                    "vision tower frozen, AdamW + warm-up/cosine, gradient accumulation to the "
                    "effective batch, DDP / FSDP / DeepSpeed ZeRO-2 through accelerate, exact resume.",
    )
    parser.add_argument("--config", required=True, type=Path, help="training YAML (eval_configs/train_*.yaml)")
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                        help="override a config field, e.g. --set max_steps=100 (repeatable)")
    parser.add_argument("--data-dir", type=Path, default=None,
                        help="folder with r2r/ and connectivity/ for periodic validation "
                             "(default: validation.data_dir)")
    parser.set_defaults(func=run_train_command)
    return parser


def make_validation_callback(config, data_dir: Path | None):
    """A ``(model, tokenizer, step) -> metrics`` callback that runs the TagaVLM agent on the first
    ``validation.max_episodes`` episodes of ``validation.split`` in the built-in harness; None when
    validation is off. Built here, in the harness layer, and handed to the recipe."""
    if config.validation.every_steps == 0:
        return None
    root = config.validation.data_dir or data_dir
    if root is None:
        raise ValueError("validation.every_steps is set but neither validation.data_dir nor --data-dir names "
                         "the folder with r2r/ and connectivity/")
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.runner import run_episodes
    from harness_adapters.camera_poses import open_image_store
    from tagavlm_plugin.agent import TagaVLMAgent, TagaVLMAgentConfig

    env = R2RBatchEnv(Path(root), config.validation.split, batch_size=config.batch.per_device_batch_size)
    items = env.data[: config.validation.max_episodes]
    store = open_image_store(config.data.image_store)

    def validate(model, tokenizer, step: int) -> dict[str, float]:
        device = str(next(model.parameters()).device)
        agent = TagaVLMAgent(TagaVLMAgentConfig(prompt=config.data.prompt, image_store=config.data.image_store,
                                                device=device, batch_size=env.batch_size),
                             model, tokenizer, store)
        results = run_episodes(env, agent, items)
        summary, _ = env.eval_metrics([{"instr_id": r.instr_id, "trajectory": r.trajectory} for r in results])
        return {"split": config.validation.split, "episodes": len(results), **summary}

    return validate


def run_train_command(args: argparse.Namespace) -> int:
    from harness_adapters.builtin.run_folder import is_main_process, open_run_folder
    from tagavlm_plugin.config_utils import load_config
    from tagavlm_plugin.training import recipe as recipe_module
    from tagavlm_plugin.training.config import TrainConfig

    # What only a train run writes into checkpoint.output_dir (a non-empty folder without them is refused).
    markers = (recipe_module.CONFIG_FILENAME, recipe_module.CHECKPOINTS_DIRNAME, recipe_module.METRICS_FILENAME,
               recipe_module.FINAL_DIRNAME)

    config = load_config(TrainConfig, args.config, args.overrides)
    # rank 0 checks and locks checkpoint.output_dir for the whole run (other ranks work inside it)
    folder = open_run_folder(config.checkpoint.output_dir, "train", markers, what="checkpoint.output_dir")
    finished, recipe = False, None
    try:  # a start that fails leaves no lock file in a folder it created (nor the folder, when still empty)
        recipe_module.check_train_inputs(config)  # the field of a missing input, before any data is read
        validate = make_validation_callback(config, args.data_dir)
        # skybox_render renders with camera poses the plugin does not read: the harness opens that store
        from harness_adapters.camera_poses import open_image_store

        store = open_image_store(config.data.image_store) if config.data.image_store.kind == "skybox_render" else None
        recipe = recipe_module.SapRecipe(config, validate=validate, image_store=store)
        recipe.setup()
        recipe.train()
        finished = True
    finally:
        if recipe is not None:
            recipe.cleanup()
        folder.close(keep=finished)
    if is_main_process():
        print(f"wrote {Path(config.checkpoint.output_dir) / recipe_module.FINAL_DIRNAME}", flush=True)
    return 0
