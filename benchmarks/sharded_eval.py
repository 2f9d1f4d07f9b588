"""Sharded ``tagavlm eval`` on CPU: 1 process vs N gloo processes (``torchrun``), side by side.

    .venv/bin/python benchmarks/sharded_eval.py [--data-dir DATA] [--ranks 2] [--repeats 1] [--quick]

The random agent on R2R ``val_unseen`` (2,349 instructions; ``--quick``: a small synthetic world
laid out like R2R, no data needed, seconds) is run
as the user runs it, a whole ``python -m harness_adapters.cli eval`` command each time (start-up,
split validation, episodes, merge and files included), first in one process, then under
``torch.distributed.run --nproc_per_node N``, alternating ``--repeats`` times into fresh folders.
It prints the median wall times and their ratio (target: N processes within 1.2x of one; the
random agent's work is tiny, so this measures what sharding adds: process group, per-rank
start-up, merge). It also times an empty launch (a gloo group that only meets at a barrier) so
that the fixed cost of the launcher can be read off, and checks that the merged files are
byte-identical to the single-process ones. Prints numbers, asserts nothing else.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA_DIR = REPO_ROOT.parent / "shared" / "data"
SPLIT = "val_unseen"
QUICK_WORLD = {"seen_houses": 1, "unseen_houses": 2, "train_paths_per_house": 1, "val_paths_per_house": 10}
"""``--quick``: a synthetic world (connectivity + annotations, no images) written in seconds."""
COMPARED_FILES = ("results.jsonl", "metrics.json", f"submit_{SPLIT}.json")
TARGET_RATIO = 1.2
EMPTY_GROUP = ("import torch.distributed as dist; dist.init_process_group('gloo'); dist.barrier(); "
               "dist.destroy_process_group()")
"""What every launch pays before any episode: launcher, ``import torch`` per rank, gloo rendezvous."""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env["CUDA_VISIBLE_DEVICES"] = ""
    return env


def _command(ranks: int, data_dir: Path, output: Path) -> list[str]:
    launcher = [sys.executable] if ranks == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks)]
    argv = ["-m", "harness_adapters.cli", "eval", "--agent", "random", "--split", SPLIT, "--data-dir", str(data_dir),
            "--output", str(output), "--no-progress"]
    return launcher + argv


def _empty_launch(ranks: int) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks),
            "--no-python", sys.executable, "-c", EMPTY_GROUP]


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=_env(), capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", type=Path, default=Path(os.environ.get("TAGAVLM_DATA_DIR", DEFAULT_DATA_DIR)))
    parser.add_argument("--ranks", type=int, default=2, help="gloo processes of the sharded run")
    parser.add_argument("--repeats", type=int, default=1, help="alternating runs of each variant")
    parser.add_argument("--quick", action="store_true", help="a small synthetic world instead of R2R (seconds)")
    args = parser.parse_args(argv)
    times: dict[int, list[float]] = {1: [], args.ranks: []}
    launch: list[float] = []
    identical = True
    with tempfile.TemporaryDirectory(prefix="sharded_eval_") as tmp:
        data_dir = args.data_dir
        if args.quick:
            sys.path.insert(0, str(REPO_ROOT))
            from harness_adapters.synthetic.world import WorldConfig, generate_world

            data_dir = generate_world(Path(tmp) / "world", WorldConfig(**QUICK_WORLD), images=False).root
        elif not (data_dir / "r2r").is_dir():
            print(f"R2R data not found at {data_dir}; pass --data-dir or set TAGAVLM_DATA_DIR")
            return 1
        for repeat in range(args.repeats):
            outputs = {}
            for ranks in times:
                outputs[ranks] = Path(tmp) / f"r{repeat}_n{ranks}"
                times[ranks].append(_timed(_command(ranks, data_dir, outputs[ranks])))
            launch.append(_timed(_empty_launch(args.ranks)))
            identical &= all((outputs[1] / name).read_bytes() == (outputs[args.ranks] / name).read_bytes()
                             for name in COMPARED_FILES)
    one, many = statistics.median(times[1]), statistics.median(times[args.ranks])
    source = "synthetic world (--quick)" if args.quick else "R2R, all episodes"
    print(f"random agent, {SPLIT} ({source}), {os.cpu_count()} cores, median of {args.repeats}")
    print(f"  1 process      : {one:7.2f} s")
    print(f"  {args.ranks} gloo procs   : {many:7.2f} s")
    fixed = statistics.median(launch)
    print(f"  ratio {args.ranks}/1        : {many / one:7.2f}x (target <= {TARGET_RATIO}x)")
    print(f"  of which launch : {fixed:7.2f} s (torchrun + import torch + gloo group, no eval); "
          f"ratio without it {(many - fixed) / one:.2f}x")
    print(f"  merged files byte-identical to 1 process: {identical}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
