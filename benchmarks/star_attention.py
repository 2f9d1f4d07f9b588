"""STAR-Att cost: plain SDPA (no bias) vs the materialised bias vs the fast folded-bias path.

Run from the repository root::

    .venv/bin/python benchmarks/star_attention.py            # full grid, about 3 minutes on 2 CPU cores
    .venv/bin/python benchmarks/star_attention.py --quick    # L=128, H=2, one run per cell: seconds (CI)

One attention call of one layer, batch 1, fp32, causal, head_dim 64, K=32 nodes whose image blocks
cover 80% of the sequence; L in {1024, 2048, 4096}, H in {8, 14} (MHA), forward (no_grad) and
forward+backward (gradients to q, k, v and the STAR weights). The three methods:

* ``plain``: transformers' ``sdpa_attention_forward`` without any bias (the cost floor);
* ``materialised``: the (B, H, L, L) STAR bias built per call and handed to transformers' sdpa as
  ``position_bias`` (merged with the causal mask into a float mask), i.e. STAR done the obvious way;
* ``fast``: ``star_sdpa_attention_forward`` (bias folded into K extra q/k dims, V zero-padded).

Time is the minimum over 2-9 timed runs (``--repeats``, ``--budget``) after one warm-up, the methods
interleaved run by run (the machine may be shared: the minimum is the least-disturbed run; the load
average is printed so a reader can judge the noise). Memory: CPU has no
``torch.cuda.max_memory_allocated``, so the warm-up run is recorded with
``torch.profiler.profile(profile_memory=True)`` and every tensor allocation and free inside the
call is replayed in time order; ``peak`` = bytes of the inputs (alive throughout, as in the CUDA
convention after ``reset_peak_memory_stats``) + the highest running total of bytes allocated during
the call. ``added`` is that running-total peak alone. It counts PyTorch tensor memory, not allocator
caching or the process RSS. Prints; never asserts.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transformers.integrations.sdpa_attention import sdpa_attention_forward  # noqa: E402

from tagavlm_plugin.star_attention import (  # noqa: E402
    TEXT_NODE,
    StarProjection,
    materialise_star_bias,
    star_sdpa_attention_forward,
)

SEQUENCE_LENGTHS = (1024, 2048, 4096)
HEAD_COUNTS = (8, 14)
QUICK_LENGTHS = (128,)
QUICK_HEAD_COUNTS = (2,)
"""``--quick``: one tiny cell per pass, so CI exercises every method, the memory replay and the table."""
NUM_NODES = 32
HEAD_DIM = 64
VISUAL_FRACTION = 0.8
"""Share of the sequence covered by node image blocks (the rest is instruction/prompt text)."""
MIB = 2**20
TARGET_TIME_RATIO = 2.0
TARGET_MEMORY_RATIO = 2.0
TARGET_SPEEDUP_VS_MATERIALISED = 3.0
METHODS = ("plain", "materialised", "fast")
MAX_REPEATS = 9


class _Layer(nn.Module):
    """The attributes the attention functions read from a Qwen2Attention module."""

    def __init__(self, num_heads: int) -> None:
        super().__init__()
        self.num_key_value_groups = 1
        self.is_causal = True
        self.layer_idx = 0
        self.star_proj = StarProjection(num_heads, init="normal", std=0.5)


@dataclass
class Inputs:
    query: torch.Tensor
    key: torch.Tensor
    value: torch.Tensor
    node_index: torch.Tensor
    node_distances: torch.Tensor

    def nbytes(self) -> int:
        tensors = (self.query, self.key, self.value, self.node_index, self.node_distances)
        return sum(t.numel() * t.element_size() for t in tensors)


def make_inputs(length: int, num_heads: int, requires_grad: bool) -> Inputs:
    generator = torch.Generator().manual_seed(0)
    shape = (1, num_heads, length, HEAD_DIM)
    tensors = [torch.randn(shape, generator=generator).requires_grad_(requires_grad) for _ in range(3)]
    tokens_per_node = int(length * VISUAL_FRACTION) // NUM_NODES
    gap = (length - tokens_per_node * NUM_NODES) // NUM_NODES  # text between blocks
    node_index = torch.full((1, length), TEXT_NODE, dtype=torch.long)
    for node in range(NUM_NODES):
        start = node * (tokens_per_node + gap) + gap
        node_index[0, start : start + tokens_per_node] = node
    distances = torch.rand(1, NUM_NODES, NUM_NODES, generator=generator) * 30.0
    return Inputs(*tensors, node_index, (distances + distances.transpose(1, 2)) / 2)


def method_call(name: str, layer: _Layer, inputs: Inputs) -> Callable[[], torch.Tensor]:
    scaling = HEAD_DIM**-0.5
    star = {"node_index": inputs.node_index, "node_distances": inputs.node_distances}
    q, k, v = inputs.query, inputs.key, inputs.value
    if name == "plain":
        return lambda: sdpa_attention_forward(layer, q, k, v, None, scaling=scaling)[0]
    if name == "materialised":

        def materialised() -> torch.Tensor:
            bias = materialise_star_bias(layer, q, k, **star)  # (B, H, L, L)
            return sdpa_attention_forward(layer, q, k, v, None, scaling=scaling, position_bias=bias)[0]

        return materialised
    return lambda: star_sdpa_attention_forward(layer, q, k, v, None, scaling=scaling, **star)[0]


def run_once(call: Callable[[], torch.Tensor], layer: _Layer, inputs: Inputs, backward: bool) -> None:
    if not backward:
        with torch.no_grad():
            call()
        return
    for tensor in (inputs.query, inputs.key, inputs.value, layer.star_proj.weight):
        tensor.grad = None
    call().sum().backward()


def added_peak_bytes(run: Callable[[], None]) -> int:
    """Highest running total of tensor bytes allocated (minus freed) while ``run`` executes."""
    from torch._C._profiler import _EventType
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        run()
    allocations = []
    pending = list(prof.profiler.kineto_results.experimental_event_tree())
    while pending:
        event = pending.pop()
        if event.tag == _EventType.Allocation:
            allocations.append((event.start_time_ns, event.extra_fields.alloc_size))
        pending.extend(event.children)
    running = peak = 0
    for _, size in sorted(allocations):
        running += size
        peak = max(peak, running)
    return peak


@dataclass
class Result:
    seconds: float
    peak_bytes: int
    added_bytes: int
    rounds: int


def measure_cell(length: int, num_heads: int, backward: bool, min_repeats: int, budget_s: float) -> dict[str, Result]:
    """All methods on the same inputs; timed runs interleave the methods so that load from other
    processes on a shared machine hits them alike, and the minimum is reported (the least-disturbed
    run). Cheap cells get more rounds (up to MAX_REPEATS) within ``budget_s``."""
    layer = _Layer(num_heads)
    inputs = make_inputs(length, num_heads, requires_grad=backward)
    baseline = inputs.nbytes() + sum(p.numel() * p.element_size() for p in layer.parameters())
    calls = {name: method_call(name, layer, inputs) for name in METHODS}
    added = {
        name: added_peak_bytes(lambda call=call: run_once(call, layer, inputs, backward))  # doubles as the warm-up
        for name, call in calls.items()
    }
    times: dict[str, list[float]] = {name: [] for name in METHODS}
    cell_start = time.perf_counter()
    rounds = 0
    while rounds < min_repeats or (rounds < MAX_REPEATS and time.perf_counter() - cell_start < budget_s):
        for name, call in calls.items():
            start = time.perf_counter()
            run_once(call, layer, inputs, backward)
            times[name].append(time.perf_counter() - start)
        rounds += 1
    return {name: Result(min(times[name]), baseline + added[name], added[name], rounds) for name in METHODS}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=2,
                        help="least timed runs per method and cell (minimum reported)")
    parser.add_argument("--budget", type=float, default=8.0, help="seconds per cell after which no new round starts")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one timed run per cell (seconds)")
    args = parser.parse_args(argv)
    lengths = QUICK_LENGTHS if args.quick else SEQUENCE_LENGTHS
    head_counts = QUICK_HEAD_COUNTS if args.quick else HEAD_COUNTS
    min_repeats, budget = (1, 0.0) if args.quick else (args.repeats, args.budget)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads on {os.cpu_count()} CPUs, fp32, batch 1, "
        f"head_dim {HEAD_DIM}, K={NUM_NODES}; load average {os.getloadavg()[0]:.1f} (1 min)"
    )
    header = (
        "| L | H | pass | plain ms | materialised ms | fast ms | fast/plain time | materialised/fast time "
        "| plain peak MiB | materialised peak MiB | fast peak MiB | fast/plain peak | fast/plain added | runs |"
    )
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    verdicts = []
    started = time.perf_counter()
    for length in lengths:
        for num_heads in head_counts:
            for backward in (False, True):
                results = measure_cell(length, num_heads, backward, min_repeats, budget)
                plain, materialised, fast = (results[name] for name in METHODS)
                time_ratio = fast.seconds / plain.seconds
                speedup = materialised.seconds / fast.seconds
                memory_ratio = fast.peak_bytes / plain.peak_bytes
                added_ratio = fast.added_bytes / max(plain.added_bytes, 1)
                print(
                    f"| {length} | {num_heads} | {'fwd+bwd' if backward else 'fwd'} "
                    f"| {plain.seconds * 1e3:.0f} | {materialised.seconds * 1e3:.0f} | {fast.seconds * 1e3:.0f} "
                    f"| {time_ratio:.2f}x | {speedup:.1f}x "
                    f"| {plain.peak_bytes / MIB:.0f} | {materialised.peak_bytes / MIB:.0f} "
                    f"| {fast.peak_bytes / MIB:.0f} "
                    f"| {memory_ratio:.2f}x | {added_ratio:.2f}x | {plain.rounds} |",
                    flush=True,
                )
                if length == SEQUENCE_LENGTHS[-1]:
                    verdicts.append(
                        f"L={length} H={num_heads} {'fwd+bwd' if backward else 'fwd'}: "
                        f"time {time_ratio:.2f}x plain ({'met' if time_ratio <= TARGET_TIME_RATIO else 'MISSED'}), "
                        f"peak {memory_ratio:.2f}x plain "
                        f"({'met' if memory_ratio <= TARGET_MEMORY_RATIO else 'MISSED'}), "
                        f"{speedup:.1f}x faster than materialised "
                        f"({'met' if speedup >= TARGET_SPEEDUP_VS_MATERIALISED else 'MISSED'})"
                    )
    print(f"\ntotal {time.perf_counter() - started:.0f} s; load average {os.getloadavg()[0]:.1f} (1 min)")
    for verdict in verdicts:
        print("target at L=4096:", verdict)


if __name__ == "__main__":
    main()
