"""The GPU check: STAR-Att kernels, a full-size TagaVLM-0.5B agent step, training and one FSDP step on CUDA.

On a fresh GPU machine (CUDA torch already installed), from the repository root, one line (the five
sections' timeouts sum to 8.6 minutes, writing the small world takes seconds; the outer ``timeout``
stops it at 9 minutes whatever happens, leaving room for a rerun)::

    pip install -q -e . && timeout 540 python benchmarks/gpu_check.py      # writes runs/gpu_check.json

(offline, with the dependencies present: ``pip install -q --no-deps --no-build-isolation -e .``)

    python benchmarks/gpu_check.py --cpu-smoke     # tiny shapes on CPU, every code path, seconds (CI)
    python benchmarks/gpu_check.py --sections train fsdp --out runs/gpu_check_train.json   # rerun some

Nothing is downloaded: the model is TagaVLM-0.5B's real architecture (SigLIP so400m-patch14-384 with
its last layer dropped, the 2-layer projector, Qwen2-0.5B: 24 layers, 14 heads of 64, 2 KV heads,
vocabulary 151,936, tied embeddings; STAR in every layer) with random weights; images, prompts and
SAP samples come from a small synthetic world written to a temporary folder, with a BPE tokenizer
trained on its prompts (so prompts are shorter in tokens than with Qwen2's tokenizer; the measured
lengths are printed). Sections, each in its own process with its own timeout, so one failure
(out of memory, a kernel that refuses a shape) loses nothing else; the JSON is rewritten after
every section, and a section that times out keeps the records it finished:

* ``attention``: one attention call of one layer, batch 1, causal, at the real head layouts of
  Qwen2-0.5B (14 heads, head_dim 64, 2 KV heads) and Qwen2-7B (28 heads, head_dim 128, 4 KV
  heads), K = 8, 20, 43 nodes (82 tokens each, fewer where they would not fit 80 % of L), L = 1,024,
  2,048, 4,096, fp32 / bf16 / fp16, forward (no grad) and forward+backward: ``plain`` =
  transformers' ``sdpa`` without bias, ``star_sdpa`` (bias folded into extra q/k dims), ``star_flex``
  (FlexAttention, the bias as a compiled ``score_mod``; bf16 and fp16 on CUDA, every dtype in the CPU
  smoke; its first call per dtype compiles, in the warm-up; ``backend`` says ``flex`` where its
  kernel ran and names the SDPA kernel of a fall-back),
  ``star_eager`` (materialised bias). Max abs error of the output (and of the q/k/v gradients) vs
  the fp32 reference of the same inputs (``star_eager`` for the STAR methods, ``sdpa`` for plain),
  median time of CUDA-event-timed runs, ``torch.cuda.max_memory_allocated`` above the inputs, and
  the SDPA backend: the one that ran (read from the profiler's op names) and, per layout / K /
  dtype, the backends that accept the extended head dim when ``torch.nn.attention.sdpa_kernel``
  allows only that one.
* ``agent``: ``TagaVLMAgent`` (bf16, constrained scoring: one prompt forward with KV cache + the
  answer continuations) at batch 1 and 8 on synthetic val_unseen episodes, decisions/s (stop's
  first token is lowered so the random model keeps exploring and prompts grow).
* ``train``: 20 optimizer steps through the SAP recipe (``tagavlm_plugin.training.recipe``) with
  bf16 autocast and gradient checkpointing, one process; step time and peak memory next to the
  README's formula (16 B per trainable + 4 B per frozen parameter + checkpointed activations) at
  the measured sequence length.
* ``fsdp``: one optimizer step through the same recipe with ``distributed.strategy: fsdp`` under
  ``torchrun --nproc_per_node 1`` (FSDP2, world size 1: nothing is sharded, the engine is exercised),
  checkpoint save included.
* ``render``: the skybox renderer's CUDA path (``SkyboxRenderer(device="cuda")``, 36 views at
  640 × 480): per viewpoint JPEG decode (host, PIL), sampling (synchronised) and the whole
  decode + texture + sampling + copy back, then ``RENDER_PIPELINE_VIEWPOINTS`` viewpoints with the
  decode in a thread pool overlapping the GPU (the bulk throughput). The views are compared with the
  CPU torch path (the reference implementation) and, when ``mattersim_render_ref/`` is found
  (``$TAGAVLM_DATA_DIR`` or ``../shared/data``), with MatterSim's own images; else a synthetic strip.

``--cpu-smoke`` (alias ``--quick``) runs every section at tiny sizes on CPU (the FSDP section runs
the recipe's DDP engine under torchrun, since accelerate cannot run FSDP without accelerator
devices). Prints one table, writes the JSON (``--out``, default ``runs/gpu_check.json``), exits 1
when a section failed. Targets the table is read against (issues 19 and 26): ``star_sdpa`` and
``star_flex`` <= 1.3x plain time at L = 4,096 in bf16 on a fused kernel (never math, never a
fall-back); full val_unseen (about 16,400 decisions) with the 0.5B model <= 5 minutes at batch 8,
i.e. >= 55 decisions/s; the renderer (issue 17) 10x MatterSim's 0.15 s per viewpoint on a GPU, i.e.
<= 15 ms per viewpoint.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import torch  # noqa: E402
from torch import nn  # noqa: E402
from transformers.integrations.sdpa_attention import sdpa_attention_forward  # noqa: E402

from tagavlm_plugin import star_flex  # noqa: E402
from tagavlm_plugin.star_attention import (  # noqa: E402
    TEXT_NODE,
    StarProjection,
    star_eager_attention_forward,
    star_flex_attention_forward,
    star_sdpa_attention_forward,
)

SIGLIP_SO400M = {"hidden_size": 1152, "intermediate_size": 4304, "num_hidden_layers": 27, "num_attention_heads": 16,
                 "image_size": 384, "patch_size": 14, "vision_use_head": False}
"""SigLIP so400m-patch14-384 (27x27 patches; the model builds 26 layers, ``vision_feature_layer=-2``)."""
QWEN2_05B = {"vocab_size": 151936, "hidden_size": 896, "intermediate_size": 4864, "num_hidden_layers": 24,
             "num_attention_heads": 14, "num_key_value_heads": 2, "max_position_embeddings": 32768,
             "rope_theta": 1_000_000.0, "tie_word_embeddings": True, "rms_norm_eps": 1e-6, "initializer_range": 0.02}
"""Qwen2-0.5B (494 M parameters with tied embeddings)."""
ATTENTION_LAYOUTS = {"qwen2-0.5b": (14, 2, 64), "qwen2-7b": (28, 4, 128)}
"""Name -> (query heads, KV heads, head_dim) of the real language models."""
SMOKE_LAYOUTS = {"tiny-gqa": (4, 2, 16)}
TOKENS_PER_NODE = 82
"""Visual tokens per node image of the released model (9x9 pooled grid + image_newline)."""
VISUAL_FRACTION = 0.8
"""Largest share of L the node blocks may cover (the rest is instruction and prompt text)."""
MAX_DISTANCE_M = 30.0
"""Node distances are drawn uniformly in [0, MAX_DISTANCE_M] metres (an R2R house's scale)."""
STAR_WEIGHT_STD = 0.5
"""STAR weights ~ N(0, 0.5): biases of several logits, a hard case for low-precision rounding."""
METHODS = ("plain", "star_sdpa", "star_flex", "star_eager")
STAR_TARGET_METHODS = ("star_sdpa", "star_flex")
"""The fast STAR kernels the <= 1.3x-plain verdict is read for."""
DEFAULT_OUT = Path("runs") / "gpu_check.json"
"""Under ``runs/`` (git-ignored), relative to where it is started: never a stray file in the repository root."""
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
MIB = 2**20
REASON_CHARS = 300
"""Longest refusal reason kept per SDPA backend."""
SDPA_OPS = {
    "aten::_scaled_dot_product_flash_attention": "flash",
    "aten::_scaled_dot_product_flash_attention_for_cpu": "flash (cpu)",
    "aten::_scaled_dot_product_efficient_attention": "efficient",
    "aten::_scaled_dot_product_cudnn_attention": "cudnn",
    "aten::_scaled_dot_product_fused_attention_overrideable": "overrideable",
    "aten::_scaled_dot_product_attention_math": "math",
}
"""Profiler op name of each SDPA backend: the one recorded in a call is the kernel that ran."""
TARGET_STAR_VS_PLAIN = 1.3
TARGET_RENDER_S = 0.015
"""Issue 17: the renderer 10x MatterSim's warm 36-view sweep (0.15 s, OSMesa, 2 cores) on a GPU."""
RENDER_PIPELINE_VIEWPOINTS = 32
RENDER_REF = Path("mattersim_render_ref") / "17DRP5sb8fy_d65b6505904448d1940e679c9a098047"
VAL_UNSEEN_DECISIONS = 16_443
"""R2R val_unseen: 2,349 instructions x ~7 decisions."""
TARGET_VAL_UNSEEN_S = 300.0
"""Issue 19's goal: full val_unseen with the 0.5B model in 5 minutes at batch 8."""
TARGET_DECISIONS_PER_S = VAL_UNSEEN_DECISIONS / TARGET_VAL_UNSEEN_S
README_05B_DDP_GB = 10.0
"""The README's computed per-GPU memory of 0.5B training (DDP, 2 samples of L = 4,300, checkpointing)."""
TRAINABLE_BYTES = 16
"""fp32 weight + fp32 gradient + AdamW m and v, per trainable parameter (the README's formula)."""
FROZEN_BYTES = 4
ACTIVATION_BYTES = 2
"""bf16 activations."""
MLP_RECOMPUTE_FACTOR = 3
"""One layer's recomputation under checkpointing is dominated by 3 MLP tensors of L x intermediate."""


@dataclass(frozen=True)
class Scale:
    """Sizes of one run: the real ones on CUDA, or tiny ones on CPU (``--cpu-smoke``)."""

    name: str
    device: str
    model_label: str
    """What the agent / training rows call the model."""
    mixed_precision: str
    """The recipe's ``distributed.mixed_precision`` (bf16 autocast on CUDA; CPU bf16 autocast is slow)."""
    agent_dtype: str
    layouts: dict[str, tuple[int, int, int]]
    nodes: tuple[int, ...]
    lengths: tuple[int, ...]
    timed_runs: int
    vision: dict[str, Any]
    text: dict[str, Any]
    tokenizer_vocab: int
    world: dict[str, Any]
    agent_batches: tuple[int, ...]
    agent_decisions: int
    train_steps: int
    train_batch: int
    timeouts_s: dict[str, int] = field(default_factory=dict)
    render_size: tuple[int, int] = (640, 480)
    render_pipeline: int = RENDER_PIPELINE_VIEWPOINTS
    flex_dtypes: tuple[str, ...] = tuple(DTYPES)
    """dtypes star_flex is measured in (each compiles its own kernels on first use)."""


FULL = Scale(
    name="full", device="cuda", model_label="TagaVLM-0.5B shape", mixed_precision="bf16", agent_dtype="bfloat16",
    layouts=ATTENTION_LAYOUTS, nodes=(8, 20, 43), lengths=(1024, 2048, 4096),
    timed_runs=10, vision=SIGLIP_SO400M, text=QWEN2_05B, tokenizer_vocab=4096,
    world={"seen_houses": 2, "unseen_houses": 3, "train_paths_per_house": 4, "val_paths_per_house": 2},
    agent_batches=(1, 8), agent_decisions=12, train_steps=20, train_batch=2,
    timeouts_s={"attention": 160, "agent": 90, "train": 130, "fsdp": 90, "render": 45},
    flex_dtypes=("bf16", "fp16"),
)
SMOKE = Scale(
    name="cpu-smoke", device="cpu", model_label="tiny", mixed_precision="no", agent_dtype="float32",
    layouts=SMOKE_LAYOUTS, nodes=(3,), lengths=(48,), timed_runs=1, vision={}, text={}, tokenizer_vocab=1024,
    world={"seen_houses": 1, "unseen_houses": 1, "train_paths_per_house": 1, "val_paths_per_house": 1},
    agent_batches=(1, 2), agent_decisions=2, train_steps=2, train_batch=1,
    timeouts_s={"attention": 360, "agent": 180, "train": 180, "fsdp": 180, "render": 180},
    render_size=(160, 120), render_pipeline=3,
)
SECTIONS = ("attention", "agent", "train", "fsdp", "render")


# --------------------------------------------------------------------------- shared helpers
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> int:
    """Start a peak-memory window; returns the bytes allocated now (the inputs)."""
    if device.type != "cuda":
        return 0
    _sync(device)
    torch.cuda.reset_peak_memory_stats(device)
    return torch.cuda.memory_allocated(device)


def _peak_mib(device: torch.device, base: int = 0) -> float | None:
    """``max_memory_allocated`` since the last reset, minus ``base``; None on CPU (no such counter)."""
    if device.type != "cuda":
        return None
    _sync(device)
    return (torch.cuda.max_memory_allocated(device) - base) / MIB


def _time_ms(call: Callable[[], Any], device: torch.device, runs: int) -> float:
    """Median of ``runs`` timed calls (CUDA events on GPU, wall clock on CPU)."""
    samples = []
    for _ in range(runs):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            call()
            end.record()
            end.synchronize()
            samples.append(start.elapsed_time(end))
        else:
            started = time.perf_counter()
            call()
            samples.append((time.perf_counter() - started) * 1e3)
    return statistics.median(samples)


def _sdpa_backend_of(call: Callable[[], Any]) -> str:
    """The SDPA backend(s) a call dispatched to, from the op names the profiler records."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        call()
    names = {event.key for event in prof.key_averages()}
    found = sorted({label for op, label in SDPA_OPS.items() if op in names})
    return "+".join(found) if found else "no sdpa"


class _Recorder:
    """JSON-lines records of one section (appended and flushed one by one, so a timeout keeps them)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, record: dict) -> None:
        with self.path.open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")


# --------------------------------------------------------------------------- attention
class _Layer(nn.Module):
    """The attributes the attention functions read from a Qwen2Attention module."""

    def __init__(self, num_heads: int, kv_heads: int, dtype: torch.dtype, device: torch.device) -> None:
        super().__init__()
        self.num_key_value_groups = num_heads // kv_heads
        self.is_causal = True
        self.layer_idx = 0
        self.star_proj = StarProjection(num_heads, init="normal", std=STAR_WEIGHT_STD, device=device, dtype=dtype)


def _node_layout(length: int, nodes: int, device: torch.device) -> tuple[torch.Tensor, int]:
    """(1, L) node index: ``nodes`` blocks of up to 82 tokens with text between them; and the block size."""
    per_node = min(TOKENS_PER_NODE, int(length * VISUAL_FRACTION) // nodes)
    gap = (length - per_node * nodes) // (nodes + 1)
    node_index = torch.full((1, length), TEXT_NODE, dtype=torch.long)
    for node in range(nodes):
        start = gap + node * (per_node + gap)
        node_index[0, start : start + per_node] = node
    return node_index.to(device), per_node


def _attention_inputs(layout: tuple[int, int, int], nodes: int, length: int, device: torch.device) -> dict:
    heads, kv_heads, head_dim = layout
    generator = torch.Generator().manual_seed(0)
    q = torch.randn(1, heads, length, head_dim, generator=generator)
    k = torch.randn(1, kv_heads, length, head_dim, generator=generator)
    v = torch.randn(1, kv_heads, length, head_dim, generator=generator)
    grad_out = torch.randn(1, length, heads, head_dim, generator=generator)
    distances = torch.rand(1, nodes, nodes, generator=generator) * MAX_DISTANCE_M
    weight = torch.randn(heads, 1, generator=generator) * STAR_WEIGHT_STD
    node_index, per_node = _node_layout(length, nodes, device)
    return {"q": q.to(device), "k": k.to(device), "v": v.to(device), "grad_out": grad_out.to(device),
            "weight": weight.to(device), "node_index": node_index, "per_node": per_node,
            "node_distances": ((distances + distances.transpose(1, 2)) / 2).to(device)}


class _AttentionCase:
    """The tensors of one (layout, K, L, dtype) cell, rounded to the dtype, and a runner per method."""

    def __init__(self, layout: tuple[int, int, int], base: dict, dtype: torch.dtype, device: torch.device) -> None:
        heads, kv_heads, head_dim = layout
        self.device = device
        self.layer = _Layer(heads, kv_heads, dtype, device)
        with torch.no_grad():
            self.layer.star_proj.weight.copy_(base["weight"].to(dtype))
        self.tensors = [base[name].to(dtype) for name in ("q", "k", "v")]
        self.grad_out = base["grad_out"].to(dtype)
        self.star = {"node_index": base["node_index"], "node_distances": base["node_distances"]}
        self.scaling = head_dim**-0.5

    def call(self, method: str, tensors: list[torch.Tensor] | None = None, layer: nn.Module | None = None):
        q, k, v = tensors if tensors is not None else self.tensors
        layer = layer if layer is not None else self.layer
        if method == "plain":
            return sdpa_attention_forward(layer, q, k, v, None, scaling=self.scaling)[0]
        forward = {"star_sdpa": star_sdpa_attention_forward, "star_flex": star_flex_attention_forward,
                   "star_eager": star_eager_attention_forward}[method]
        return forward(layer, q, k, v, None, scaling=self.scaling, **self.star)[0]

    def run(self, method: str, backward: bool) -> Callable[[], Any]:
        """A closure doing one pass: the output (no grad), or with ``backward`` the q/k/v gradients."""
        if not backward:
            def forward() -> torch.Tensor:
                with torch.no_grad():
                    return self.call(method)
            return forward
        leaves = [t.detach().requires_grad_(True) for t in self.tensors]

        def forward_backward() -> list[torch.Tensor]:
            output = self.call(method, leaves)
            return list(torch.autograd.grad(output, leaves, self.grad_out))
        return forward_backward

    def reference(self, method: str) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """fp32 output and q/k/v gradients of the same (dtype-rounded) inputs: ``star_eager`` for the STAR
        methods, ``sdpa`` for plain."""
        leaves = [t.detach().float().requires_grad_(True) for t in self.tensors]
        heads = self.layer.star_proj.out_features
        layer = _Layer(heads, heads // self.layer.num_key_value_groups, torch.float32, self.device)
        with torch.no_grad():
            layer.star_proj.weight.copy_(self.layer.star_proj.weight.float())
        output = self.call("plain" if method == "plain" else "star_eager", leaves, layer)
        grads = torch.autograd.grad(output, leaves, self.grad_out.float())
        return output.detach(), list(grads)


def _max_error(result: Any, reference: Any) -> float:
    if isinstance(result, torch.Tensor):
        return float((result.float() - reference).abs().max())
    return max(float((got.float() - want).abs().max()) for got, want in zip(result, reference))


def _backend_support(case: _AttentionCase, method: str) -> dict[str, str]:
    """Each SDPA backend alone (``sdpa_kernel``): ``ok`` or the first line of why it refused the call."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    support = {}
    for backend in (SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.CUDNN_ATTENTION,
                    SDPBackend.MATH):
        with warnings.catch_warnings(record=True) as caught:  # PyTorch warns why a backend refuses, then raises
            warnings.simplefilter("always")
            try:
                with sdpa_kernel([backend]):
                    case.run(method, backward=True)()
                support[backend.name.lower()] = "ok"
            except RuntimeError as exc:
                reasons = [str(w.message).strip().splitlines()[0] for w in caught if str(w.message).strip()]
                first = (str(exc).strip().splitlines() or ["refused"])[0]
                support[backend.name.lower()] = "; ".join(reasons or [first])[:REASON_CHARS]
    return support


def section_attention(scale: Scale, recorder: _Recorder, assets: dict) -> None:
    device = torch.device(scale.device)
    for layout_name, layout in scale.layouts.items():
        for nodes in scale.nodes:
            for length in scale.lengths:
                base = _attention_inputs(layout, nodes, length, device)
                for dtype_name, dtype in DTYPES.items():
                    case = _AttentionCase(layout, base, dtype, device)
                    cell = {"kind": "attention", "layout": layout_name, "heads": layout[0], "kv_heads": layout[1],
                            "head_dim": layout[2], "nodes": nodes, "length": length,
                            "tokens_per_node": base["per_node"],
                            "dtype": dtype_name}
                    if length == scale.lengths[0]:
                        recorder.write({**cell, "kind": "sdpa_support",
                                        "star_sdpa": _backend_support(case, "star_sdpa"),
                                        "plain": _backend_support(case, "plain")})
                    references = {m: case.reference(m) for m in ("plain", "star_eager")}
                    for backward in (False, True):
                        for method in METHODS:
                            if method == "star_flex" and dtype_name not in scale.flex_dtypes:
                                continue
                            reference = references["plain" if method == "plain" else "star_eager"]
                            run = case.run(method, backward)
                            try:
                                flex_calls = star_flex.kernel_calls
                                backend = _sdpa_backend_of(run)  # doubles as the warm-up (and star_flex's compile)
                                if method == "star_flex":
                                    backend = "flex" if star_flex.kernel_calls > flex_calls else \
                                        f"fall-back to star_sdpa: {backend}"
                                base_bytes = _reset_peak(device)
                                result = run()
                                peak = _peak_mib(device, base_bytes)
                                error = _max_error(result, reference[1] if backward else reference[0])
                                milliseconds = _time_ms(run, device, scale.timed_runs)
                                del result
                            except RuntimeError as exc:  # out of memory, or a kernel refusing the shape
                                message = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
                                recorder.write({**cell, "pass": "fwd+bwd" if backward else "fwd", "method": method,
                                                "error": f"{type(exc).__name__}: {message}"})
                                if device.type == "cuda":
                                    torch.cuda.empty_cache()
                                continue
                            recorder.write({**cell, "pass": "fwd+bwd" if backward else "fwd", "method": method,
                                            "ms": milliseconds, "peak_added_mib": peak, "max_abs_err": error,
                                            "backend": backend})
                    del case, references
                del base
                if device.type == "cuda":
                    torch.cuda.empty_cache()


# --------------------------------------------------------------------------- assets (world, samples, tokenizer)
def prepare_assets(scale: Scale, folder: Path) -> dict:
    """A synthetic world, its SAP training samples and a BPE trained on its prompts, under ``folder``."""
    from harness_adapters.builtin.sap_builder import SapBuildConfig, build_sap, r2r_split_source
    from harness_adapters.demo.pipeline import tokenizer_texts
    from harness_adapters.synthetic.world import WorldConfig, generate_world
    from tagavlm_plugin.prompt import NODE_ANSWER_TEMPLATE, PromptConfig
    from tagavlm_plugin.tokenization import train_tiny_tokenizer

    started = time.perf_counter()
    world = generate_world(folder / "world", WorldConfig(seed=0, **scale.world), workers=min(4, os.cpu_count() or 1))
    sap = folder / "sap"
    build_sap(SapBuildConfig(sources=(r2r_split_source(world.root, "train"),)), sap)
    texts = tokenizer_texts(world, sap, PromptConfig())
    texts.append(" ".join(NODE_ANSWER_TEMPLATE.format(index=i) for i in range(max(FULL.nodes) + 1)))
    tokenizer = train_tiny_tokenizer(texts, vocab_size=scale.tokenizer_vocab)
    tokenizer.save_pretrained(str(folder / "tokenizer"))
    return {"world": str(world.root), "sap": str(sap), "tokenizer": str(folder / "tokenizer"),
            "tokenizer_vocab": len(tokenizer), "seconds": time.perf_counter() - started}


def _load_world(assets: dict):
    from harness_adapters.synthetic.world import load_world

    return load_world(Path(assets["world"]))


def _model_config(scale: Scale, tokenizer) -> Any:
    from tagavlm_plugin.presets import tiny_config
    from tagavlm_plugin.tokenization import image_token_id

    text = {"vocab_size": scale.text.get("vocab_size", len(tokenizer)), **scale.text}
    return tiny_config(vision=scale.vision, text=text, image_token_id=image_token_id(tokenizer), star_init="normal")


class _LengthProbe:
    """Sequence lengths (after image expansion) and batch sizes of the language model's forwards."""

    def __init__(self, language_model: nn.Module) -> None:
        self.shapes: list[tuple[int, int]] = []
        self.handle = language_model.register_forward_pre_hook(self._hook, with_kwargs=True)

    def _hook(self, module, args, kwargs) -> None:
        embeds = kwargs.get("inputs_embeds")
        if embeds is not None:
            self.shapes.append((int(embeds.shape[0]), int(embeds.shape[1])))

    def longest(self) -> int:
        return max((length for _, length in self.shapes), default=0)


# --------------------------------------------------------------------------- agent

def section_agent(scale: Scale, recorder: _Recorder, assets: dict) -> None:
    from transformers import AutoTokenizer

    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.episodes import load_episodes
    from harness_adapters.builtin.runner import run_episodes
    from tagavlm_plugin.agent import TagaVLMAgent, TagaVLMAgentConfig
    from tagavlm_plugin.config_utils import from_dict
    from tagavlm_plugin.image_stores import open_image_store
    from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration

    device = torch.device(scale.device)
    dtype = scale.agent_dtype
    world = _load_world(assets)
    tokenizer = AutoTokenizer.from_pretrained(assets["tokenizer"])
    torch.manual_seed(0)
    with device:
        model = TagaVLMForConditionalGeneration(_model_config(scale, tokenizer)).eval()
    parameters = sum(p.numel() for p in model.parameters())
    store = open_image_store(world.image_store_config(cache_size=4096))
    items = load_episodes(world.root, "val_unseen")
    from benchmarks.agent_step import lower_stop  # the same stop penalty as the CPU agent benchmark

    handle = lower_stop(model, tokenizer)
    probe = _LengthProbe(model.model.language_model)
    for batch in scale.agent_batches:
        episodes = items[:batch]
        options = {"device": scale.device, "dtype": dtype, "batch_size": batch, "max_decisions": scale.agent_decisions}
        agent = TagaVLMAgent(from_dict(TagaVLMAgentConfig, options), model, tokenizer, store)
        env = R2RBatchEnv(world.root, "val_unseen", batch_size=batch)
        run_episodes(env, agent, episodes, max_decisions=1)  # warm-up: kernels, allocator
        agent = TagaVLMAgent(from_dict(TagaVLMAgentConfig, options), model, tokenizer, store)
        probe.shapes.clear()
        base = _reset_peak(device)
        _sync(device)
        started = time.perf_counter()
        run_episodes(env, agent, episodes, max_decisions=scale.agent_decisions)
        _sync(device)
        seconds = time.perf_counter() - started
        decisions = agent.stats.decisions
        recorder.write({"kind": "agent", "batch": batch, "episodes": len(episodes), "decisions": decisions,
                        "seconds": seconds, "decisions_per_s": decisions / seconds,
                        "ms_per_decision": 1e3 * seconds / decisions, "model_s": agent.stats.model_seconds,
                        "vision_s": agent.stats.vision_seconds, "longest_prompt_tokens": probe.longest(),
                        "peak_mib": _peak_mib(device), "peak_added_mib": _peak_mib(device, base),
                        "dtype": dtype, "parameters": parameters, "model": scale.model_label,
                        "val_unseen_estimate_s": VAL_UNSEEN_DECISIONS / (decisions / seconds)})
    handle.remove()
    probe.handle.remove()


# --------------------------------------------------------------------------- training (the recipe)
def _train_config(scale: Scale, assets: dict, strategy: str, steps: int, output: Path) -> Any:
    from tagavlm_plugin.training.config import (
        BatchSection,
        CheckpointSection,
        DataSection,
        DistributedSection,
        LoggingSection,
        ModelSection,
        OptimSection,
        TrainConfig,
    )

    world = _load_world(assets)
    overrides: dict[str, Any] = {"vision": dict(scale.vision), "text": dict(scale.text), "star_init": "normal"}
    return TrainConfig(
        max_steps=steps,
        seed=0,
        model=ModelSection(preset="tiny", preset_overrides=overrides, tokenizer=Path(assets["tokenizer"]),
                           gradient_checkpointing=True),
        data=DataSection(train=[Path(assets["sap"])], image_store=world.image_store_config(cache_size=4096)),
        optim=OptimSection(lr=1e-5),
        batch=BatchSection(effective_batch_size=scale.train_batch, per_device_batch_size=scale.train_batch),
        distributed=DistributedSection(strategy=strategy, mixed_precision=scale.mixed_precision),
        checkpoint=CheckpointSection(output_dir=output, save_every_steps=0, keep_last=1, resume="never"),
        logging=LoggingSection(log_every_steps=1, progress_bar=False),
    )


def _computed_memory_mib(model: nn.Module, batch: int, length: int) -> float:
    """The README's formula at this batch and sequence length: 16 B per trainable and 4 B per frozen
    parameter, plus checkpointed layer inputs and one layer's MLP recomputation in bf16."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    text = model.config.text_config
    saved = batch * length * text.hidden_size * ACTIVATION_BYTES * text.num_hidden_layers
    recompute = batch * MLP_RECOMPUTE_FACTOR * length * text.intermediate_size * ACTIVATION_BYTES
    return (trainable * TRAINABLE_BYTES + frozen * FROZEN_BYTES + saved + recompute) / MIB


def _run_recipe(scale: Scale, recorder: _Recorder, assets: dict, strategy: str, steps: int, kind: str) -> None:
    from tagavlm_plugin.training.recipe import METRICS_FILENAME, SapRecipe

    device = torch.device(scale.device)
    marks: dict[str, float | None] = {}

    class MeasuredRecipe(SapRecipe):
        """The recipe unchanged; the loop's end (time, peak memory) is noted before the checkpoint save."""

        def save_checkpoint(self) -> Path:
            if "loop_end" not in marks:
                marks["loop_end"], marks["loop_peak_mib"] = time.perf_counter(), _peak_mib(self.accelerator.device)
            return super().save_checkpoint()

    with tempfile.TemporaryDirectory(dir=assets.get("scratch")) as tmp:
        recipe = MeasuredRecipe(_train_config(scale, assets, strategy, steps, Path(tmp) / "run"))
        try:
            started = time.perf_counter()
            recipe.setup()
            setup_s = time.perf_counter() - started
            model = recipe.accelerator.unwrap_model(recipe.model)
            probe = _LengthProbe(model.model.language_model)
            _reset_peak(recipe.accelerator.device)
            train_started = time.perf_counter()
            recipe.train()
            total_s = time.perf_counter() - train_started
            records = [json.loads(line) for line in (Path(tmp) / "run" / METRICS_FILENAME).read_text().splitlines()]
            step_s = [scale.train_batch / r["samples_per_s"] for r in records if r.get("samples_per_s")]
            longest = probe.longest()
            if not recipe.accelerator.is_main_process:
                return
            loop_s = marks["loop_end"] - train_started
            recorder.write({
                "kind": kind, "strategy": strategy,
                "engine": str(recipe.accelerator.distributed_type).rsplit(".", 1)[-1],
                "mixed_precision": recipe.accelerator.mixed_precision, "gradient_checkpointing": True,
                "model": scale.model_label, "steps": steps, "batch": scale.train_batch, "longest_sequence": longest,
                "setup_s": setup_s, "first_step_s": step_s[0] if step_s else None,
                "median_step_s": statistics.median(step_s[1:] or step_s) if step_s else None,
                "loop_s": loop_s, "save_s": total_s - loop_s, "final_loss": records[-1].get("loss"),
                "peak_mib": marks["loop_peak_mib"], "device": str(device),
                "computed_mib": _computed_memory_mib(model, scale.train_batch, longest),
                "trainable": sum(recipe.trainable_counts.values()),
                "parameters": sum(p.numel() for p in model.parameters()),
            })
        finally:
            recipe.cleanup()


def section_train(scale: Scale, recorder: _Recorder, assets: dict) -> None:
    _run_recipe(scale, recorder, assets, "single", scale.train_steps, "train")


def section_fsdp(scale: Scale, recorder: _Recorder, assets: dict) -> None:
    """Runs inside ``torchrun --nproc_per_node 1``; FSDP on CUDA, the DDP engine on CPU (smoke)."""
    _run_recipe(scale, recorder, assets, "fsdp" if scale.device == "cuda" else "ddp", 1, "fsdp")


# --------------------------------------------------------------------------- render
def _render_strips(assets: dict) -> list[dict]:
    """MatterSim's reference strips (with their views) when the data folder has them, else a synthetic strip."""
    from benchmarks.rendering import POSE, synthetic_strip_jpeg

    data_dir = Path(os.environ.get("TAGAVLM_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))
    folder = data_dir / RENDER_REF
    if (folder / "meta.json").is_file():
        pose = json.loads((folder / "meta.json").read_text())["pose_row_major_4x4"]
        return [{"name": name, "jpeg": (folder / f"input_{name}.jpg").read_bytes(), "pose": pose,
                 "reference": folder} for name in ("checker", "smooth")]
    return [{"name": "synthetic", "jpeg": synthetic_strip_jpeg(Path(assets["scratch"])), "pose": POSE,
             "reference": None}]


def section_render(scale: Scale, recorder: _Recorder, assets: dict) -> None:
    import io
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np
    from PIL import Image

    from tagavlm_plugin.constants import NUM_VIEWS
    from tagavlm_plugin.skybox_renderer import Camera, CubeTexture, SkyboxRenderer

    device = torch.device(scale.device)
    width, height = scale.render_size
    camera = Camera(width=width, height=height)
    renderer = SkyboxRenderer(camera, device=device, backend="torch")
    host = SkyboxRenderer(camera, device="cpu", backend="torch")
    threads = max(1, min(8, os.cpu_count() or 1))
    for strip in _render_strips(assets):
        data, pose = strip["jpeg"], strip["pose"]

        def decode(data: bytes = data) -> np.ndarray:
            with Image.open(io.BytesIO(data)) as image:
                return np.asarray(image.convert("RGB"))

        def texture(data: bytes = data) -> CubeTexture:
            return CubeTexture.from_strip(decode(data), device)  # host work only; the atlas is built on first use

        def viewpoint(pose: list = pose) -> torch.Tensor:
            return renderer.render_discrete(texture(), pose).cpu()

        views = viewpoint()
        decoded = texture()
        decoded.atlas  # noqa: B018 - uploaded once for the sampling-only timing
        runs = scale.timed_runs
        record = {"kind": "render", "strip": strip["name"], "size": f"{width}x{height}", "views": NUM_VIEWS,
                  "device": str(device), "decode_ms": _time_ms(decode, torch.device("cpu"), runs),
                  "sampling_ms": _time_ms(lambda: renderer.render_discrete(decoded, pose), device, runs),
                  "viewpoint_ms": _time_ms(viewpoint, torch.device("cpu"), runs)}
        count = scale.render_pipeline
        with ThreadPoolExecutor(threads) as pool:
            started = time.perf_counter()
            for item in pool.map(lambda _: texture(), range(count)):
                renderer.render_discrete(item, pose).cpu()
            record["pipelined_ms_per_viewpoint"] = (time.perf_counter() - started) * 1e3 / count
        record["decode_threads"] = threads
        expected = host.render_discrete(CubeTexture.from_strip(decode()), pose)
        diff = (views.int() - expected.int()).abs()
        record["vs_cpu_max_diff"] = int(diff.max())
        record["vs_cpu_fraction_differing"] = float((diff > 0).float().mean())
        if strip["reference"] is not None and (width, height) == (640, 480):
            within, errors = [], []
            for index in range(NUM_VIEWS):
                with Image.open(strip["reference"] / f"{strip['name']}_v{index:02d}.png") as image:
                    ref = torch.from_numpy(np.asarray(image.convert("RGB")).copy()).int()
                gap = (views[index].int() - ref).abs()
                within.append(float((gap <= 2).all(dim=-1).float().mean()))
                errors.append(float(gap.float().mean()))
            record["mattersim_min_fraction_within_2"] = min(within)
            record["mattersim_max_mae"] = max(errors)
        recorder.write(record)


SECTION_FUNCTIONS = {"attention": section_attention, "agent": section_agent, "train": section_train,
                     "fsdp": section_fsdp, "render": section_render}


# --------------------------------------------------------------------------- orchestration
def _section_command(name: str, smoke: bool, assets_file: Path, records: Path) -> list[str]:
    script = [str(Path(__file__).resolve()), "--section", name, "--assets", str(assets_file), "--records", str(records)]
    if smoke:
        script.append("--cpu-smoke")
    if name == "fsdp":
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1", *script]
    return [sys.executable, *script]


def _run_section(name: str, scale: Scale, assets_file: Path, folder: Path) -> dict:
    """The section in a fresh process (its own CUDA context and peak memory) under its timeout."""
    records = folder / f"{name}.jsonl"
    command = _section_command(name, scale is SMOKE, assets_file, records)
    timeout = scale.timeouts_s[name]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    for key in ("ACCELERATE_USE_FSDP", "ACCELERATE_USE_DEEPSPEED"):  # the recipe's config decides the engine
        env.pop(key, None)
    started = time.perf_counter()
    # A session of its own, so a timeout kills torchrun's worker too (it would keep the GPU otherwise).
    with subprocess.Popen(command, env=env, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as process:
        try:
            _, stderr = process.communicate(timeout=timeout)
            status, returncode = ("ok" if process.returncode == 0 else "failed"), process.returncode
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            _, stderr = process.communicate()
            status, returncode = "timeout", None
    rows = [json.loads(line) for line in records.read_text().splitlines()] if records.exists() else []
    outcome = {"status": status, "returncode": returncode, "seconds": time.perf_counter() - started,
               "timeout_s": timeout, "records": rows}
    if status != "ok":
        outcome["error_tail"] = stderr[-4000:]
    return outcome


def _machine(scale: Scale) -> dict:
    info = {"torch": torch.__version__, "python": platform.python_version(), "cpus": os.cpu_count(),
            "scale": scale.name}
    if torch.cuda.is_available():
        info.update(device=torch.cuda.get_device_name(0), cuda=torch.version.cuda,
                    memory_gib=torch.cuda.get_device_properties(0).total_memory / 2**30)
    else:
        info["device"] = "cpu"
    return info


def _fmt(value: Any, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if value != 0 and abs(value) < 10 ** -digits:
            return f"{value:.1e}"
        return f"{value:.{digits}f}"
    return str(value)


def table_rows(report: dict) -> list[list[str]]:
    """One row per measured case: section, case, dtype, pass, ms, ratio to the baseline, peak, error, note."""
    rows = []
    sections = report["sections"]
    attention = [r for r in sections.get("attention", {}).get("records", []) if r["kind"] == "attention"]
    plain_ms = {(r["layout"], r["nodes"], r["length"], r["dtype"], r["pass"]): r.get("ms")
                for r in attention if r["method"] == "plain"}
    for r in attention:
        key = (r["layout"], r["nodes"], r["length"], r["dtype"], r["pass"])
        ratio = r["ms"] / plain_ms[key] if r.get("ms") and plain_ms.get(key) else None
        rows.append(["attention", f"{r['layout']} K={r['nodes']} L={r['length']} {r['method']}", r["dtype"], r["pass"],
                     _fmt(r.get("ms"), 2), _fmt(ratio, 2) + ("x" if ratio else ""), _fmt(r.get("peak_added_mib")),
                     _fmt(r.get("max_abs_err"), 4), r.get("backend", r.get("error", ""))])
    for r in sections.get("attention", {}).get("records", []):
        if r["kind"] == "sdpa_support":
            for method in ("star_sdpa", "plain"):
                accepted = [name for name, verdict in r[method].items() if verdict == "ok"]
                rows.append(["sdpa backends", f"{r['layout']} K={r['nodes']} {method} "
                             f"(head dim {r['head_dim']}{'+ext' if method == 'star_sdpa' else ''})", r["dtype"],
                             "fwd+bwd", "-", "-", "-", "-", "accepts: " + (", ".join(accepted) or "none")])
    for r in sections.get("agent", {}).get("records", []):
        rows.append(["agent", f"{r['model']} constrained, batch {r['batch']}, {r['decisions']} decisions, "
                     f"prompt <= {r['longest_prompt_tokens']} tokens", r["dtype"], "fwd", _fmt(r["ms_per_decision"]),
                     "-", _fmt(r["peak_mib"]), "-", f"{r['decisions_per_s']:.1f} decisions/s "
                     f"(val_unseen ~{r['val_unseen_estimate_s']:.0f} s)"])
    for name in ("train", "fsdp"):
        for r in sections.get(name, {}).get("records", []):
            rows.append([name, f"{r['model']} {r['engine']} {r['steps']} step(s), batch {r['batch']}, "
                         f"L <= {r['longest_sequence']}, grad checkpointing", r["mixed_precision"], "fwd+bwd+step",
                         _fmt(None if r["median_step_s"] is None else 1e3 * r["median_step_s"]),
                         "-", _fmt(r["peak_mib"]), "-",
                         f"computed {r['computed_mib']:.0f} MiB (README formula at this L; README: "
                         f"~{README_05B_DDP_GB:.0f} GB at 2 x 4,300); setup {r['setup_s']:.1f} s, "
                         f"save {r['save_s']:.1f} s, loss {_fmt(r['final_loss'], 3)}"])
    for r in sections.get("render", {}).get("records", []):
        versus = (f"vs CPU torch path: max diff {r['vs_cpu_max_diff']}/255 on "
                  f"{100 * r['vs_cpu_fraction_differing']:.3f}%")
        if "mattersim_max_mae" in r:
            versus += (f"; vs MatterSim: >= {100 * r['mattersim_min_fraction_within_2']:.3f}% within 2/255, "
                       f"MAE <= {r['mattersim_max_mae']:.3f}")
        rows.append(["render", f"{r['strip']} strip, {r['views']} views at {r['size']}: decode + texture + sampling + "
                     f"copy back (decode {r['decode_ms']:.1f} ms, sampling {r['sampling_ms']:.1f} ms)", "uint8", "-",
                     _fmt(r["viewpoint_ms"]), "-", "-", "-",
                     f"pipelined ({r['decode_threads']} decode threads): {r['pipelined_ms_per_viewpoint']:.1f} ms "
                     f"per viewpoint; {versus}"])
    for name, outcome in sections.items():
        if outcome["status"] != "ok":
            last = (outcome.get("error_tail") or "").strip().splitlines()
            rows.append([name, f"section {outcome['status']} after {outcome['seconds']:.0f} s", "-", "-", "-", "-",
                         "-", "-", last[-1][:200] if last else ""])
    return rows


def verdicts(report: dict) -> list[str]:
    """Issue 19's targets read against the measured rows (at the longest L, bf16; the largest agent batch)."""
    sections = report["sections"]
    attention = [r for r in sections.get("attention", {}).get("records", []) if r["kind"] == "attention"]
    longest = max((r["length"] for r in attention), default=None)
    plain = {(r["layout"], r["nodes"], r["pass"]): r.get("ms") for r in attention
             if r["method"] == "plain" and r["length"] == longest and r["dtype"] == "bf16"}
    out = []
    for r in attention:
        if r["method"] not in STAR_TARGET_METHODS or r["length"] != longest or r["dtype"] != "bf16":
            continue
        base = plain.get((r["layout"], r["nodes"], r["pass"]))
        if not (r.get("ms") and base):
            out.append(f"{r['method']} {r['layout']} K={r['nodes']} L={longest} bf16 {r['pass']}: not measured "
                       f"({r.get('error', '')})")
            continue
        ratio = r["ms"] / base
        fused = r["backend"] not in ("math", "no sdpa") and "fall-back" not in r["backend"]
        met = "met" if ratio <= TARGET_STAR_VS_PLAIN and fused else "MISSED"
        out.append(f"{r['method']} {r['layout']} K={r['nodes']} L={longest} bf16 {r['pass']}: {ratio:.2f}x plain "
                   f"on {r['backend']} (target <= {TARGET_STAR_VS_PLAIN}x on a fused kernel: {met})")
    agent = sections.get("agent", {}).get("records", [])
    if agent:
        r = max(agent, key=lambda record: record["batch"])
        met = "met" if r["decisions_per_s"] >= TARGET_DECISIONS_PER_S else "MISSED"
        out.append(f"agent batch {r['batch']}: {r['decisions_per_s']:.1f} decisions/s, val_unseen ~"
                   f"{r['val_unseen_estimate_s']:.0f} s (target <= {TARGET_VAL_UNSEEN_S:.0f} s: {met})")
    for r in sections.get("render", {}).get("records", []):
        best = min(r["viewpoint_ms"], r["pipelined_ms_per_viewpoint"]) / 1e3
        met = "met" if best <= TARGET_RENDER_S else "MISSED"
        out.append(f"render {r['strip']} on {r['device']}: {r['viewpoint_ms']:.1f} ms per viewpoint alone, "
                   f"{r['pipelined_ms_per_viewpoint']:.1f} ms pipelined (target <= {1e3 * TARGET_RENDER_S:.0f} ms, "
                   f"10x MatterSim: {met})")
    for name in ("train", "fsdp"):
        for r in sections.get(name, {}).get("records", []):
            if r["peak_mib"] is not None:
                out.append(f"{name}: peak {r['peak_mib']:.0f} MiB = {r['peak_mib'] / r['computed_mib']:.2f}x the "
                           f"README formula at L = {r['longest_sequence']} ({r['computed_mib']:.0f} MiB)")
    return out


def print_table(report: dict) -> None:
    header = ["section", "case", "dtype", "pass", "ms", "vs plain", "peak MiB", "max abs err", "backend / note"]
    machine = report["machine"]
    print(f"GPU check ({machine['scale']}): {machine['device']}, torch {machine['torch']}")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in table_rows(report):
        print("| " + " | ".join(row) + " |")
    for line in report.get("verdicts", []):
        print("target:", line)


def _worker(args: argparse.Namespace, scale: Scale) -> int:
    torch.manual_seed(0)
    assets = json.loads(Path(args.assets).read_text())
    SECTION_FUNCTIONS[args.section](scale, _Recorder(Path(args.records)), assets)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cpu-smoke", "--quick", dest="cpu_smoke", action="store_true",
                        help="tiny shapes on CPU: every code path in seconds (CI)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help=f"JSON report, rewritten per section (default {DEFAULT_OUT})")
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    parser.add_argument("--section", choices=SECTIONS, help=argparse.SUPPRESS)  # worker process
    parser.add_argument("--assets", help=argparse.SUPPRESS)
    parser.add_argument("--records", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    scale = SMOKE if args.cpu_smoke else FULL
    if args.section:
        return _worker(args, scale)
    if scale is FULL and not torch.cuda.is_available():
        print("gpu_check: error: no CUDA device (torch.cuda.is_available() is False); "
              "run with --cpu-smoke for the CPU code-path check", file=sys.stderr)
        return 2
    report: dict[str, Any] = {"machine": _machine(scale), "sections": {}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as tmp:
        folder = Path(tmp)
        started = time.perf_counter()
        assets = prepare_assets(scale, folder / "assets")
        assets["scratch"] = str(folder)
        report["assets_s"] = time.perf_counter() - started
        assets_file = folder / "assets.json"
        assets_file.write_text(json.dumps(assets))
        for name in args.sections:
            report["sections"][name] = _run_section(name, scale, assets_file, folder)
            outcome = report["sections"][name]
            print(f"[gpu_check] {name}: {outcome['status']} in {outcome['seconds']:.0f} s "
                  f"({len(outcome['records'])} records)", file=sys.stderr, flush=True)
            args.out.write_text(json.dumps(report, indent=1, default=str))
    report["total_s"] = time.perf_counter() - started
    report["verdicts"] = verdicts(report)
    args.out.write_text(json.dumps(report, indent=1, default=str))
    print_table(report)
    print(f"JSON: {args.out}")
    return 0 if all(o["status"] == "ok" for o in report["sections"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
