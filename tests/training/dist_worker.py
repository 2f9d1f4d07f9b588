"""Run the SAP recipe from a config and dump this process's weights (launched by the tests).

    python tests/training/dist_worker.py CONFIG OUT_DIR                  # one process
    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/training/dist_worker.py CONFIG OUT_DIR

Each process writes ``OUT_DIR/rank{r}.safetensors`` with the weights it holds after training, so
the test can check that all ranks agree (not just the checkpoint the main process saved).
"""
from __future__ import annotations

import sys
from pathlib import Path

from safetensors.torch import save_file

from tagavlm_plugin.config_utils import load_config
from tagavlm_plugin.training.config import TrainConfig
from tagavlm_plugin.training.recipe import SapRecipe


def main(config_path: str, out_dir: str) -> None:
    recipe = SapRecipe(load_config(TrainConfig, config_path))
    try:
        recipe.setup()
        recipe.train()
        acc = recipe.accelerator
        weights = acc.unwrap_model(recipe.model).state_dict()
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        save_file({k: v.detach().contiguous() for k, v in weights.items()},
                  str(Path(out_dir) / f"rank{acc.process_index}.safetensors"))
        print(f"rank {acc.process_index}/{acc.num_processes}: accumulation {recipe.plan.accumulation_steps}")
    finally:
        recipe.cleanup()


if __name__ == "__main__":
    main(*sys.argv[1:3])
