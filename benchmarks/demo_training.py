"""Demo training throughput, side by side: the two model variants trained one after the other (each
with every core) vs. at the same time (one process each, ``cores // 2`` threads), the two modes
of ``harness_adapters.demo.pipeline.train_variants`` (``train.parallel``). Prints numbers, asserts nothing.

    .venv/bin/python benchmarks/demo_training.py [--steps 60] [--houses 6] [--repeats 1]
    .venv/bin/python benchmarks/demo_training.py --quick    # 2 steps on 1 house: both modes' code paths (CI)

Set-up: a small synthetic world (``--houses`` training houses, rendered into a temporary cache),
the demo preset's model and batch, ``--steps`` optimizer steps per variant, ``--retrain`` so every
round trains afresh. Wall time covers the whole phase (process start-up and imports of the
parallel mode included), so short runs understate the parallel gain a little.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import torch  # noqa: E402

from harness_adapters.demo.pipeline import (  # noqa: E402
    MODEL_VARIANTS,
    ensure_sap_samples,
    ensure_tokenizer,
    ensure_world_cached,
    load_demo_config,
    train_variants,
    usable_cores,
)

QUICK = {"steps": 2, "houses": 1, "repeats": 1}
"""``--quick``: both modes once, two steps each, on the smallest world."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=60, help="optimizer steps per variant")
    parser.add_argument("--houses", type=int, default=6, help="training houses of the world")
    parser.add_argument("--repeats", type=int, default=1, help="rounds of (one after the other, at once)")
    parser.add_argument("--quick", action="store_true", help="tiny run (seconds): " + ", ".join(
        f"--{key} {value}" for key, value in QUICK.items()))
    args = parser.parse_args(argv)
    if args.quick:
        vars(args).update(QUICK)
    cores = usable_cores()
    if cores < 2:
        print("one usable core: the parallel mode would train in turn, nothing to compare")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp)
        base = [f"world.seen_houses={args.houses}", "world.unseen_houses=1", "world.train_paths_per_house=6",
                f"train.max_steps={args.steps}"]
        cfg = load_demo_config(None, base, cache_dir=cache)
        world = ensure_world_cached(cfg, cache)
        sap, _ = ensure_sap_samples(world, cache)
        tokenizer, _ = ensure_tokenizer(cfg, world, sap, cache)
        rows: dict[str, list[float]] = {"one after the other": [], "at the same time": []}
        for _ in range(args.repeats):
            # train.threads (the demo's default: 1, for weights independent of the machine) is set per mode
            # so the comparison stays the one that matters for speed: every core in turn vs. cores // 2 each.
            modes = (("one after the other", False, cores), ("at the same time", True, max(1, cores // 2)))
            for mode, parallel, threads in modes:
                run_cfg = load_demo_config(None, [*base, f"train.parallel={str(parallel).lower()}",
                                                  f"train.threads={threads}"], cache_dir=cache)
                torch.set_num_threads(cores)
                started = time.perf_counter()
                train_variants(run_cfg, list(MODEL_VARIANTS), world, sap, tokenizer, cache, retrain=True,
                               log=lambda message: None, poll_s=1.0)
                rows[mode].append(time.perf_counter() - started)
    steps = args.steps * len(MODEL_VARIANTS)
    print(f"{cores} cores, {len(MODEL_VARIANTS)} variants x {args.steps} steps of "
          f"{cfg.train.effective_batch_size} samples (pool_stride {cfg.model.pool_stride})")
    print("| mode | wall s (best) | steps/s |")
    print("| --- | ---: | ---: |")
    for mode, times in rows.items():
        print(f"| {mode} | {min(times):.1f} | {steps / min(times):.2f} |")
    ratio = min(rows["one after the other"]) / min(rows["at the same time"])
    print(f"at the same time / one after the other: {ratio:.2f}x the throughput")
    return 0


if __name__ == "__main__":
    sys.exit(main())
