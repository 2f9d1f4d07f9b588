"""STAR-Att cost on CPU: plain SDPA (no bias) vs star_flex vs star_sdpa vs star_eager, one layer's forward.

Run from the repository root::

    .venv/bin/python benchmarks/star_attention.py            # full grid, about 5 minutes on 2 CPU cores
    .venv/bin/python benchmarks/star_attention.py --quick    # L=256, tiny heads, one run per cell: seconds (CI)

One attention call, batch 1, fp32, causal, Qwen2-0.5B's head layout (14 query heads, 2 KV heads,
head_dim 64), K = 8 / 20 / 43 nodes of 82 tokens each (fewer where 80 % of L would not hold them), L =
1,024 / 2,048 / 4,096, forward under ``no_grad`` (FlexAttention has no CPU backward, so CPU training runs
``star_sdpa``; its forward+backward cost is in docs/PERFORMANCE.md). The methods:

* ``plain``: transformers' ``sdpa_attention_forward`` without any bias (the cost floor);
* ``star_flex``: ``star_flex_attention_forward`` (FlexAttention, the bias as a compiled ``score_mod``);
  the per-forward plan (token codes, BlockMask) is built once and shared by the model's layers, so it is
  timed on its own (``plan ms``) and the per-layer call reuses it, as in the model;
* ``star_sdpa``: ``star_sdpa_attention_forward`` (bias folded into K extra q/k dims);
* ``star_eager``: ``star_eager_attention_forward`` (the materialised (B, H, L, L) bias);
* ``flex_no_bias`` (diagnostic): the same compiled FlexAttention kernel and BlockMask without a
  ``score_mod``: ``flex_no_bias / plain`` is the CPU kernel's own cost, ``(star_flex - flex_no_bias) / plain``
  the bias gather's.

Time is the median of timed runs (``--repeats``, at least 3) after a warm-up, the methods interleaved run
by run so that load from other processes on a shared machine hits them alike; the load average is
printed. The first star_flex call of the process compiles FlexAttention (printed, with the number of
compiled graphs after the grid: a new L must not add one). Memory: CPU has no
``torch.cuda.max_memory_allocated``, so the warm-up run is recorded with
``torch.profiler.profile(profile_memory=True)`` and every tensor allocation and free inside the call is
replayed in time order; ``peak`` = bytes of the inputs + the highest running total of bytes allocated
during the call. It counts PyTorch tensor memory, not allocator caching or the process RSS. Prints;
never asserts.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transformers.integrations.sdpa_attention import sdpa_attention_forward  # noqa: E402

from tagavlm_plugin import star_flex  # noqa: E402
from tagavlm_plugin.star_attention import (  # noqa: E402
    TEXT_NODE,
    StarProjection,
    star_eager_attention_forward,
    star_flex_attention_forward,
    star_sdpa_attention_forward,
)

SEQUENCE_LENGTHS = (1024, 2048, 4096)
NODE_COUNTS = (8, 20, 43)
HEADS, KV_HEADS, HEAD_DIM = 14, 2, 64
"""Qwen2-0.5B's attention layout."""
QUICK_LENGTHS = (256,)
QUICK_NODE_COUNTS = (3,)
QUICK_LAYOUT = (4, 2, 16)
"""``--quick``: one tiny cell (the tiny model's heads), so CI exercises every method, the replay and the table."""
TOKENS_PER_NODE = 82
VISUAL_FRACTION = 0.8
"""Largest share of L the node blocks may cover (the rest is instruction/prompt text)."""
MIB = 2**20
TARGET_FLEX_VS_PLAIN_TIME = 1.15
TARGET_FLEX_VS_PLAIN_PEAK = 1.2
METHODS = ("plain", "star_flex", "star_sdpa", "star_eager", "flex_no_bias")


class _Layer(nn.Module):
    """The attributes the attention functions read from a Qwen2Attention module."""

    def __init__(self, num_heads: int, kv_heads: int) -> None:
        super().__init__()
        self.num_key_value_groups = num_heads // kv_heads
        self.is_causal = True
        self.layer_idx = 1  # not layer 0: the per-forward value check of node_index is not part of a layer's cost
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


def node_layout(length: int, nodes: int) -> tuple[torch.Tensor, int]:
    """(1, L) node index: ``nodes`` contiguous blocks of up to 82 tokens with text between them."""
    per_node = min(TOKENS_PER_NODE, int(length * VISUAL_FRACTION) // nodes)
    gap = (length - per_node * nodes) // (nodes + 1)
    node_index = torch.full((1, length), TEXT_NODE, dtype=torch.long)
    for node in range(nodes):
        start = gap + node * (per_node + gap)
        node_index[0, start : start + per_node] = node
    return node_index, per_node


def make_inputs(length: int, nodes: int, layout: tuple[int, int, int]) -> Inputs:
    heads, kv_heads, head_dim = layout
    generator = torch.Generator().manual_seed(0)
    query = torch.randn(1, heads, length, head_dim, generator=generator)
    key, value = (torch.randn(1, kv_heads, length, head_dim, generator=generator) for _ in range(2))
    node_index, _ = node_layout(length, nodes)
    distances = torch.rand(1, nodes, nodes, generator=generator) * 30.0
    return Inputs(query, key, value, node_index, (distances + distances.transpose(1, 2)) / 2)


def method_call(name: str, layer: _Layer, inputs: Inputs) -> Callable[[], torch.Tensor]:
    scaling = inputs.query.shape[-1] ** -0.5
    star = {"node_index": inputs.node_index, "node_distances": inputs.node_distances}
    q, k, v = inputs.query, inputs.key, inputs.value
    forward = {"star_flex": star_flex_attention_forward, "star_sdpa": star_sdpa_attention_forward,
               "star_eager": star_eager_attention_forward}
    if name == "plain":
        return lambda: sdpa_attention_forward(layer, q, k, v, None, scaling=scaling)[0]
    if name == "flex_no_bias":
        def no_bias() -> torch.Tensor:
            plan = star_flex._plan  # built by the star_flex call of the same cell
            kernel = star_flex._compiled_flex()
            return kernel(q, k, v, block_mask=plan.block_mask, scale=scaling, enable_gqa=q.shape[1] != k.shape[1])
        return no_bias
    return lambda: forward[name](layer, q, k, v, None, scaling=scaling, **star)[0]


def plan_seconds(layer: _Layer, inputs: Inputs, repeats: int) -> float:
    """Median time to build star_flex's per-forward plan (token codes, key rows, BlockMask), done once per
    forward and shared by every layer."""
    from tagavlm_plugin.star_attention import _star_rows

    q, k = inputs.query, inputs.key
    samples = []
    for _ in range(max(repeats, 1)):
        started = time.perf_counter()
        rows = _star_rows(layer, q, k, inputs.node_index, inputs.node_distances)
        star_flex._plan = None
        star_flex._get_plan(rows, inputs.node_index, inputs.node_distances, None, q, k, None)
        samples.append(time.perf_counter() - started)
    return statistics.median(samples)


def added_peak_bytes(run: Callable[[], object]) -> int:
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


def measure_cell(length: int, nodes: int, layout: tuple[int, int, int],
                 repeats: int) -> tuple[dict[str, Result], float]:
    """All methods on the same inputs, interleaved run by run; medians. Also the star_flex plan's build time."""
    layer = _Layer(layout[0], layout[1])
    inputs = make_inputs(length, nodes, layout)
    baseline = inputs.nbytes()
    calls = {name: method_call(name, layer, inputs) for name in METHODS}
    with torch.no_grad():
        plan_s = plan_seconds(layer, inputs, repeats)
        calls["star_flex"]()  # compiles on the process's first call; builds the plan the timed calls share
        if star_flex._plan is None or star_flex._plan.block_mask is None:
            calls.pop("flex_no_bias")  # star_flex fell back to star_sdpa here
        added = {name: added_peak_bytes(call) for name, call in calls.items()}  # doubles as the warm-up
        times: dict[str, list[float]] = {name: [] for name in calls}
        for _ in range(repeats):
            for name, call in calls.items():
                started = time.perf_counter()
                call()
                times[name].append(time.perf_counter() - started)
    medians = {name: statistics.median(samples) for name, samples in times.items()}
    return {name: Result(medians[name], baseline + added[name]) for name in calls}, plan_s


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per method and cell (median reported)")
    parser.add_argument("--lengths", type=int, nargs="+", help="override the sequence lengths")
    parser.add_argument("--nodes", type=int, nargs="+", help="override the node counts")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one timed run per cell (seconds)")
    args = parser.parse_args(argv)
    lengths = args.lengths or (QUICK_LENGTHS if args.quick else SEQUENCE_LENGTHS)
    node_counts = args.nodes or (QUICK_NODE_COUNTS if args.quick else NODE_COUNTS)
    layout = QUICK_LAYOUT if args.quick else (HEADS, KV_HEADS, HEAD_DIM)
    repeats = 1 if args.quick else max(args.repeats, 3)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads on {os.cpu_count()} CPUs, fp32, batch 1, "
          f"{layout[0]} heads / {layout[1]} KV heads, head_dim {layout[2]}, forward (no_grad); "
          f"load average {os.getloadavg()[0]:.1f} (1 min)")
    flex_reason = star_flex.unavailable_reason(torch.device("cpu"))
    if flex_reason:
        print(f"star_flex cannot run here ({flex_reason}): its column is star_sdpa's fall-back")
    header = ("| K | L | plain ms | star_flex ms | star_sdpa ms | star_eager ms | flex/plain | sdpa/plain | "
              "flex/sdpa | plain MiB | flex MiB | sdpa MiB | eager MiB | flex/plain peak | sdpa/plain peak | "
              "flex plan ms | flex no bias/plain |")
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    from torch._dynamo.utils import counters

    verdicts = []
    graphs_after_first = None
    started = time.perf_counter()
    for nodes in node_counts:
        for length in lengths:
            results, plan_s = measure_cell(length, nodes, layout, repeats)
            if graphs_after_first is None:
                graphs_after_first = counters["stats"]["unique_graphs"]
            plain, flex, fast, eager = (results[name] for name in METHODS[:4])
            no_bias = results.get("flex_no_bias")
            no_bias_ratio = "-" if no_bias is None else f"{no_bias.seconds / plain.seconds:.2f}x"
            flex_ratio, sdpa_ratio = flex.seconds / plain.seconds, fast.seconds / plain.seconds
            flex_peak, sdpa_peak = flex.peak_bytes / plain.peak_bytes, fast.peak_bytes / plain.peak_bytes
            print(f"| {nodes} | {length} | {plain.seconds * 1e3:.0f} | {flex.seconds * 1e3:.0f} "
                  f"| {fast.seconds * 1e3:.0f} | {eager.seconds * 1e3:.0f} | {flex_ratio:.2f}x | {sdpa_ratio:.2f}x "
                  f"| {flex.seconds / fast.seconds:.2f}x | {plain.peak_bytes / MIB:.0f} | {flex.peak_bytes / MIB:.0f} "
                  f"| {fast.peak_bytes / MIB:.0f} | {eager.peak_bytes / MIB:.0f} | {flex_peak:.2f}x | {sdpa_peak:.2f}x "
                  f"| {plan_s * 1e3:.1f} | {no_bias_ratio} |", flush=True)
            if length == max(lengths):
                time_met = "met" if flex_ratio <= TARGET_FLEX_VS_PLAIN_TIME else "MISSED"
                peak_met = "met" if flex_peak <= TARGET_FLEX_VS_PLAIN_PEAK else "MISSED"
                verdicts.append(f"K={nodes} L={length}: star_flex {flex_ratio:.2f}x plain time (target <= "
                                f"{TARGET_FLEX_VS_PLAIN_TIME}x: {time_met}), {flex_peak:.2f}x plain peak (target <= "
                                f"{TARGET_FLEX_VS_PLAIN_PEAK}x: {peak_met})")
            if length >= 2048:
                faster = "met" if flex.seconds < fast.seconds else "MISSED"
                verdicts.append(f"K={nodes} L={length}: star_flex {fast.seconds / flex.seconds:.2f}x faster than "
                                f"star_sdpa (target > 1: {faster})")
    compile_s = star_flex.compile_seconds.get(("cpu", torch.float32))
    print(f"\ntotal {time.perf_counter() - started:.0f} s; load average {os.getloadavg()[0]:.1f} (1 min)")
    print(f"star_flex first call (compile) {'-' if compile_s is None else f'{compile_s:.1f} s'}; compiled graphs: "
          f"{graphs_after_first} after the first cell, {counters['stats']['unique_graphs']} after all "
          f"{len(lengths) * len(node_counts)} cells (a new L or K must not add one)")
    for verdict in verdicts:
        print("target:", verdict)


if __name__ == "__main__":
    main()
