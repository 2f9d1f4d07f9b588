"""Speed of the built-in harness on real R2R val_unseen (prints numbers, asserts nothing).

    .venv/bin/python benchmarks/harness.py [--data-dir DATA] [--split val_unseen]
    .venv/bin/python benchmarks/harness.py --quick    # a tiny synthetic world instead of R2R: the code paths (CI)

Reports: (1) a full ``tagavlm eval`` of the ``shortest`` agent, data loading, all-pairs shortest
paths, metrics and output files included (fresh process state, temporary output folder);
(2) its episodes/s; (3) the per-decision harness overhead (observation building + executing the
move), measured with the runner alone and an agent that costs nothing.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from harness_adapters.builtin.evaluate import DATA_DIR_ENV, EvalConfig, run_evaluation  # noqa: E402

DEFAULT_DATA_DIR = REPO_ROOT.parent / "shared" / "data"
OVERHEAD_REPEATS = 3
QUICK_WORLD = {"seen_houses": 1, "unseen_houses": 1, "train_paths_per_house": 1, "val_paths_per_house": 2}
"""``--quick``: a synthetic world laid out like R2R (connectivity + annotations, no images), seconds to write."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", type=Path, default=Path(os.environ.get(DATA_DIR_ENV, DEFAULT_DATA_DIR)))
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--quick", action="store_true",
                        help="run on a tiny synthetic world (no R2R data needed), one overhead repeat")
    args = parser.parse_args(argv)
    with ExitStack() as stack:
        data_dir, repeats = args.data_dir, OVERHEAD_REPEATS
        if args.quick:
            from harness_adapters.synthetic.world import WorldConfig, generate_world

            world_dir = Path(stack.enter_context(tempfile.TemporaryDirectory())) / "world"
            data_dir, repeats = generate_world(world_dir, WorldConfig(**QUICK_WORLD), images=False).root, 1
        elif not (data_dir / "r2r").is_dir():
            print(f"R2R data not found at {data_dir}; pass --data-dir or set {DATA_DIR_ENV}")
            return 1
        return _measure(data_dir, args.split, args.batch_size, repeats)


def _measure(data_dir: Path, split: str, batch_size: int, repeats: int) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        outcome = run_evaluation(EvalConfig(agent="shortest", split=split, data_dir=data_dir,
                                            output=Path(tmp) / "run", batch_size=batch_size, progress=False),
                                 stream=open(os.devnull, "w"))
        total = time.perf_counter() - start
    m = outcome.metrics
    print(f"full {split} eval, shortest agent, data loading included: {total:.2f} s "
          f"for {outcome.episodes} episodes = {outcome.episodes / total:.0f} episodes/s")
    print(f"  SR {m['sr']:.2f}  OSR {m['oracle_sr']:.2f}  SPL {m['spl']:.2f}  NE {m['nav_error']:.3f}  "
          f"TL {m['lengths']:.4f}  nDTW {m['nDTW']:.2f}")

    from harness_adapters.builtin.baselines import ShortestAgent
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.runner import run_episodes

    t0 = time.perf_counter()
    env = R2RBatchEnv(data_dir, split, batch_size=batch_size)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    for scan in env.scans:
        env.connectivity.graph(scan).shortest_paths
    t_apsp = time.perf_counter() - t0
    print(f"  load graphs + episodes {t_load:.2f} s, all-pairs shortest paths of {len(env.scans)} scans {t_apsp:.2f} s")

    agent = ShortestAgent(env.shortest_paths)
    best = float("inf")
    decisions = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        results = run_episodes(env, agent, env.data)
        best = min(best, time.perf_counter() - t0)
        decisions = sum(r.decisions for r in results)
    print(f"  runner only (warm caches): {best:.2f} s for {decisions} decisions = "
          f"{1e6 * best / decisions:.0f} us per decision (observation + move + agent lookup), "
          f"{len(env.data) / best:.0f} episodes/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
