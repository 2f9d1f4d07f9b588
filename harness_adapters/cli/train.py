"""The ``tagavlm build-sap`` and ``tagavlm train`` subcommands (registered by ``harness_adapters.cli``).

    tagavlm build-sap --data-dir $DATA --split train --output data/sap/r2r_train
    tagavlm build-sap --data-dir $DATA --dataset reverie --split train --output data/sap/reverie_train
    tagavlm build-sap --data-dir $DATA --split train \\
        --aug data/hm3d/R2R_scalevln_aug.json --aug-connectivity data/hm3d/connectivity --output data/sap/stage1
    tagavlm train --config eval_configs/train_stage2_r2r.yaml [--set optim.lr=2e-5 ...]
    accelerate launch --config_file eval_configs/accelerate_fsdp.yaml -m harness_adapters.cli train --config ...

``train`` is the torchtune-style recipe of ``tagavlm_plugin.training.recipe``; this layer adds what
only a harness can give it: periodic validation through the built-in R2R harness (injected as a
callback, so ``tagavlm_plugin`` never imports ``harness_adapters``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable


def add_build_sap_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm build-sap``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "build-sap",
        help="cut ground-truth paths (R2R, R4R, REVERIE) into single-step action prediction samples",
        description="Replay every instruction's ground-truth path through the agent's topological map "
                    "and write one SAP sample per step (JSON lines + manifest.json); on REVERIE also one "
                    "grounding sample per instruction whose target is visible from the path's last "
                    "viewpoint. Resumable: rerun the same command to finish an interrupted build.",
    )
    parser.add_argument("--data-dir", required=True, type=Path,
                        help="folder with the dataset's folder (r2r/, r4r/, reverie/) and connectivity/")
    parser.add_argument("--dataset", default=None,
                        help="dataset of the --split files: r2r (default), r4r, reverie (any registered one)")
    parser.add_argument("--split", action="append", default=None, dest="splits",
                        help="split of --dataset to include (repeatable; default: train)")
    parser.add_argument("--aug", action="append", default=[], type=Path, metavar="FILE",
                        help="augmentation annotations in R2R format (repeatable, paired with --aug-connectivity)")
    parser.add_argument("--aug-connectivity", action="append", default=[], type=Path, metavar="DIR",
                        help="connectivity folder of the matching --aug file")
    parser.add_argument("--max-instructions", type=int, default=None,
                        help="build only the first N instructions (quick looks)")
    parser.add_argument("--output", required=True, type=Path, help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_build_sap_command)
    return parser


def run_build_sap_command(args: argparse.Namespace) -> int:
    from harness_adapters.builtin.sap_builder import (
        SapBuildConfig,
        augmentation_source,
        build_sap,
        dataset_split_source,
    )

    if len(args.aug) != len(args.aug_connectivity):
        print(f"tagavlm build-sap: error: {len(args.aug)} --aug file(s) but {len(args.aug_connectivity)} "
              "--aug-connectivity folder(s); give one folder per file", file=sys.stderr)
        return 2
    try:
        sources = [dataset_split_source(args.data_dir, split, args.dataset) for split in (args.splits or ["train"])]
        sources += [augmentation_source(file, conn, f"aug_{i}_{Path(file).stem}")
                    for i, (file, conn) in enumerate(zip(args.aug, args.aug_connectivity))]
        config = SapBuildConfig(sources=tuple(sources), max_instructions=args.max_instructions)
    except (FileNotFoundError, ValueError) as exc:
        print(f"tagavlm build-sap: error: {exc}", file=sys.stderr)
        return 2
    bar = None
    progress: Callable[[int, int], None] | None = None
    if not args.no_progress:
        from tqdm import tqdm

        def progress(done: int, total: int) -> None:
            nonlocal bar
            if bar is None:
                bar = tqdm(total=total, initial=done - 1, unit="instr", desc="build-sap")
            bar.update(1)
    try:
        report = build_sap(config, args.output, progress=progress)
    except (FileNotFoundError, ValueError) as exc:
        print(f"tagavlm build-sap: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if bar is not None:
            bar.close()
    print(f"{report.samples} SAP samples ({report.stop_samples} stop) from {report.instructions} instructions "
          f"({report.resumed_instructions} already built) in {report.seconds:.1f} s -> {args.output}")
    if config.grounding:
        print(f"{report.navigation_samples} navigation + {report.grounding_samples} grounding samples "
              f"(up to {report.max_objects} objects); {report.grounding_skipped} instructions without a grounding "
              "sample: their target is not visible from the last viewpoint")
    return 0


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
    from tagavlm_plugin.config_utils import ConfigError, load_config
    from tagavlm_plugin.training import recipe as recipe_module
    from tagavlm_plugin.training.config import TrainConfig

    # What only a train run writes into checkpoint.output_dir (a non-empty folder without them is refused).
    markers = (recipe_module.CONFIG_FILENAME, recipe_module.CHECKPOINTS_DIRNAME, recipe_module.METRICS_FILENAME,
               recipe_module.FINAL_DIRNAME)

    try:
        config = load_config(TrainConfig, args.config, args.overrides)
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"tagavlm train: error: {exc}", file=sys.stderr)
        return 2
    try:  # rank 0 checks and locks checkpoint.output_dir for the whole run (other ranks work inside it)
        folder = open_run_folder(config.checkpoint.output_dir, "train", markers, what="checkpoint.output_dir")
    except ConfigError as exc:
        print(f"tagavlm train: {exc}", file=sys.stderr)
        return 2
    finished, recipe = False, None
    try:  # a start that fails leaves no lock file in a folder it created (nor the folder, when still empty)
        try:
            recipe_module.check_train_inputs(config)  # the field of a missing input, before any data is read
            validate = make_validation_callback(config, args.data_dir)
            # skybox_render renders with camera poses the plugin does not read: the harness opens that store
            from harness_adapters.camera_poses import open_image_store

            store = (open_image_store(config.data.image_store)
                     if config.data.image_store.kind == "skybox_render" else None)
        except (ConfigError, ValueError, FileNotFoundError) as exc:
            print(f"tagavlm train: error: {exc}", file=sys.stderr)
            return 2
        recipe = recipe_module.SapRecipe(config, validate=validate, image_store=store)
        try:
            recipe.setup()
            recipe.train()
            finished = True
        except ConfigError as exc:
            print(f"tagavlm train: error: {exc}", file=sys.stderr)
            return 2
    finally:
        if recipe is not None:
            recipe.cleanup()
        folder.close(keep=finished)
    if is_main_process():
        print(f"wrote {Path(config.checkpoint.output_dir) / recipe_module.FINAL_DIRNAME}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m harness_adapters.cli.train {build-sap,train} ...``: the two commands without the
    rest of the ``tagavlm`` CLI (what launchers such as ``torchrun`` can run directly)."""
    parser = argparse.ArgumentParser(prog="python -m harness_adapters.cli.train")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    add_build_sap_command(subparsers)
    add_train_command(subparsers)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
