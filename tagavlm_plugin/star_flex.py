"""The FlexAttention machinery behind ``attn_implementation="star_flex"`` (``star_attention.py``).

STAR's bias ``-w_h * D[n(p), n(q)]`` is a function of the two tokens' node columns only, so it is a
FlexAttention ``score_mod``. With token codes ``0`` = text, ``1..K`` = node column + 1, the plan of a
forward (shared by all layers) holds ``key_rows[b, i, kv] = D[b, i-1, n(kv)]`` for a visual key (0 for a
text key, and 0 on the diagonal, so same-node pairs get 0) and every layer adds its own weights::

    score_mod(score, b, h, q, kv) = score + (-w_h) * key_rows[b, q_code[b, q], kv]

The CPU kernel turns every load indexed by ``kv`` into an 8-lane gather; this form has one per score
(a per-head ``(K+1)^2`` table indexed by both codes has two: measured 2.7x vs 2.35x plain at L = 4,096).
Where a call holds queries at or after the authors' ``star_prompt_length`` P (their decode-time bias
``b_h`` on prompt keys), the table form is used: code ``K+1`` = a generated query or a text key at or
after P, ``table[b, h, i, j] = -w_h * D[b, i-1, j-1]`` for two nodes, ``b_h`` for a generated query on
a prompt key. Neither adds q/k width (``star_sdpa``'s cost) or an L x L tensor (``star_eager``'s).

The causal + padding mask becomes a ``BlockMask`` built from its block structure directly (a few
(B, L / 128) tensors, never an L x L one), once per forward and shared by every layer; blocks every
query of which sees every key are "full" (no mask evaluation), those no query sees are skipped.

Compilation: ``torch.compile(flex_attention, dynamic=True)`` once per process, so q/k/v and the
BlockMask tensors are symbolic in batch and length, while every tensor the ``score_mod`` / ``mask_mod``
captures has a fixed capacity shape (batch, length and node count rounded up, grown by doubling) and is
marked static: a new prompt length does not recompile (dynamo still specialises batch 1 and 1- or
2-block lengths, so batch 1 above 256 tokens is one graph; each capacity growth adds one). Captured
tensors whose size follows L trip a code-generation bug of the CPU flex template in torch 2.13 under
dynamic shapes (an undeclared ``cur_kvSplitSize<N>`` in the generated C++); fixed capacities avoid it.

Where FlexAttention cannot run, :func:`fallback_reason` names why and ``star_sdpa`` computes the same
numbers: no C++ compiler on a CPU machine or a failed first compile (logged once, then ``star_sdpa``
for that device and dtype for the rest of the process), a gradient wanted on CPU (FlexAttention has
no CPU backward: CPU training runs ``star_sdpa``), dropout, a float or non-causal mask; and quietly
where the STAR bias is zero (text-only prompts, decoding steps: plain SDPA is the cheapest exact
kernel there).
"""
from __future__ import annotations

import logging
import shutil
import time
import weakref
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

logger = logging.getLogger(__name__)

BLOCK_SIZE = 128
"""FlexAttention's sparse block (query and key side)."""
MIN_BATCH_CAPACITY = 1
MIN_LENGTH_CAPACITY = 4096
"""Initial capacities of the captured buffers (doubled when a call needs more, which compiles one more
graph): small, so the (batch, K + 2, length) key rows stay ~1 MiB at batch 1."""
MIN_NODE_CAPACITY = 48
"""Initial node-code capacity of the bias table: K + 2 codes, R2R's maximum is K = 43."""
QUIET_REASONS = frozenset({"zero bias", "single query", "prompt length inside the node index"})
"""Fall-backs that are the normal, exact and cheaper path for that call: not logged."""


@dataclass
class _Capacity:
    batch: int = MIN_BATCH_CAPACITY
    length: int = MIN_LENGTH_CAPACITY
    nodes: int = MIN_NODE_CAPACITY

    def fit(self, batch: int, length: int, codes: int) -> None:
        grown = False
        while self.batch < batch:
            self.batch, grown = 2 * self.batch, True
        while self.length < length:
            self.length, grown = 2 * self.length, True
        while self.nodes < codes:
            self.nodes, grown = 2 * self.nodes, True
        if grown:
            logger.info("star_flex: buffer capacity grown to batch %d, length %d, %d node codes (one recompile)",
                        self.batch, self.length, self.nodes)


_capacity = _Capacity()
_compiled: Callable[..., torch.Tensor] | None = None
_compile_state: dict[tuple[str, torch.dtype], str] = {}
"""(device type, dtype) -> "ok" after a first successful call, or why FlexAttention failed to compile."""
_logged: set[str] = set()
kernel_calls = 0
"""FlexAttention calls made so far (the tests check the kernel really ran, not a fall-back)."""
compile_seconds: dict[tuple[str, torch.dtype], float] = {}
"""(device type, dtype) -> seconds the first (compiling) call took; read by the benchmarks."""


def log_fallback(reason: str) -> None:
    """Log each (non-quiet) reason for handing a call to ``star_sdpa`` once per process."""
    if reason in QUIET_REASONS or reason in _logged:
        return
    _logged.add(reason)
    logger.warning("star_flex: using star_sdpa instead (%s); logged once", reason)


def unavailable_reason(device: torch.device) -> str | None:
    """Why FlexAttention cannot run on ``device`` at all in this process, or None."""
    if device.type not in ("cpu", "cuda"):
        return f"FlexAttention is not supported on device type {device.type!r}"
    try:
        import torch.nn.attention.flex_attention  # noqa: F401
    except ImportError:
        return f"torch {torch.__version__} has no torch.nn.attention.flex_attention (2.5 or newer needed)"
    if device.type == "cpu":
        from torch._inductor import config as inductor_config

        compiler = inductor_config.cpp.cxx[0] if isinstance(inductor_config.cpp.cxx, tuple) else None
        candidates = [compiler] if compiler else ["g++", "c++", "clang++"]
        if not any(shutil.which(name) for name in candidates):
            return "no C++ compiler for FlexAttention's CPU kernel (install g++)"
    return None


def fallback_reason(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    attention_mask: torch.Tensor | None,
    causal: bool,
    dropout: float,
    rows: Any,
    prompt_length: int | None,
) -> str | None:
    """Why this call goes to ``star_sdpa`` instead, or None when FlexAttention computes it."""
    if rows is None:
        return "zero bias"
    if query.shape[2] == 1:
        return "single query"
    if dropout > 0.0:
        return "attention dropout"
    weight = getattr(module, "star_proj").weight
    wants_gradient = torch.is_grad_enabled() and any(
        tensor.requires_grad for tensor in (query, key, weight))
    if wants_gradient and query.device.type == "cpu":
        return "a gradient on CPU: FlexAttention has no CPU backward"
    unavailable = unavailable_reason(query.device) or _compile_state.get((query.device.type, query.dtype), "ok")
    if unavailable != "ok":
        return unavailable
    if attention_mask is not None:
        if attention_mask.dtype != torch.bool:
            return "a float attention mask"
        if attention_mask.ndim != 4 or attention_mask.shape[1] != 1:
            return f"an attention mask of shape {tuple(attention_mask.shape)} (expected (B, 1, L_q, L_kv))"
    elif not causal:
        return "a non-causal call without a mask"
    if prompt_length is not None and prompt_length < rows.key_nodes.shape[1] and bool(
            (rows.key_nodes[:, prompt_length:] >= 0).any()):
        return "prompt length inside the node index"
    return None


# --------------------------------------------------------------------------- the per-forward plan
@dataclass
class _Plan:
    """Everything of one forward that every layer shares: token codes, the BlockMask, the key."""

    node_index: Any
    attention_mask: Any
    shape: tuple
    distances: Any
    query_codes: torch.Tensor
    """(capacity batch, capacity length) int32."""
    key_codes: torch.Tensor
    key_rows: torch.Tensor | None
    """(capacity batch, capacity codes, capacity length) float32 ``D[n(q), n(kv)]`` per query code, or None
    where the call has generated queries (then the per-layer table)."""
    block_mask: Any
    """A ``BlockMask``, or None when the mask is not causal-and-padding (then ``star_sdpa``)."""
    mask_buffers: tuple
    generated_code: int


_plan: _Plan | None = None


def _ref(tensor: torch.Tensor | None) -> Callable[[], Any]:
    return (lambda: None) if tensor is None else weakref.ref(tensor)


def _key_validity(attention_mask: torch.Tensor | None, batch: int, query_length: int, key_length: int,
                  device: torch.device) -> torch.Tensor | None:
    """(B, L_kv) bool: keys that are not padding, when ``attention_mask`` is exactly causal & those keys
    (what transformers' ``sdpa_mask`` builds for Qwen2); None for any other mask (sliding window, custom)."""
    if attention_mask is None:
        return torch.ones(batch, key_length, dtype=torch.bool, device=device)
    mask = attention_mask[:, 0].expand(batch, query_length, key_length)  # (B, L_q, L_kv)
    valid = mask[:, -1, :]  # (B, L_kv): the last query is the last position, so causality hides no key from it
    offset = key_length - query_length
    positions_q = torch.arange(offset, key_length, device=device)[:, None]  # (L_q, 1)
    positions_k = torch.arange(key_length, device=device)[None, :]  # (1, L_kv)
    expected = (positions_q >= positions_k)[None] & valid[:, None, :]  # (B, L_q, L_kv)
    return valid if torch.equal(mask, expected) else None


def _dense_to_ordered(blocks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 1, nQ, nK) bool -> per-row block counts (B, 1, nQ) and block indices, those present first."""
    blocks = blocks.to(torch.int32)
    counts = blocks.sum(dim=-1, dtype=torch.int32)
    indices = torch.argsort(blocks, dim=-1, descending=True, stable=True).to(torch.int32)
    return counts.contiguous(), indices.contiguous()


def _block_mask(valid: torch.Tensor, query_length: int, key_length: int, valid_buffer: torch.Tensor,
                offset_buffer: torch.Tensor) -> Any:
    """The causal & key-padding ``BlockMask`` from its block structure (no L x L tensor)."""
    from torch.nn.attention.flex_attention import BlockMask

    batch, device = valid.shape[0], valid.device
    query_blocks = -(-query_length // BLOCK_SIZE)
    key_blocks = -(-key_length // BLOCK_SIZE)
    offset = key_length - query_length
    padded = torch.zeros(batch, key_blocks * BLOCK_SIZE, dtype=torch.bool, device=device)
    padded[:, :key_length] = valid
    padded = padded.view(batch, key_blocks, BLOCK_SIZE)  # (B, nK, BS)
    block_start = torch.arange(key_blocks, device=device) * BLOCK_SIZE  # (nK,)
    block_length = (key_length - block_start).clamp(max=BLOCK_SIZE)  # (nK,)
    inside = torch.arange(BLOCK_SIZE, device=device)  # (BS,)
    never = key_length + query_length  # larger than any position
    first_valid = torch.where(padded, block_start[:, None] + inside, never).amin(dim=-1)  # (B, nK)
    all_valid = padded.sum(dim=-1) == block_length  # (B, nK)
    query_start = torch.arange(query_blocks, device=device) * BLOCK_SIZE + offset  # (nQ,)
    query_last = (torch.arange(1, query_blocks + 1, device=device) * BLOCK_SIZE).clamp(max=query_length) - 1 + offset
    key_last = block_start + block_length - 1  # (nK,)
    some = first_valid[:, None, :] <= query_last[None, :, None]  # (B, nQ, nK): some query sees some key
    full = all_valid[:, None, :] & (key_last[None, None, :] <= query_start[None, :, None])  # every query, every key
    partial = some & ~full
    kv_counts, kv_indices = _dense_to_ordered(partial[:, None])
    full_counts, full_indices = _dense_to_ordered(full[:, None])

    def mask_mod(b, h, q_idx, kv_idx):
        return (q_idx + offset_buffer[0] >= kv_idx) & valid_buffer[b, kv_idx]

    return BlockMask.from_kv_blocks(kv_counts, kv_indices, full_counts, full_indices, BLOCK_SIZE=BLOCK_SIZE,
                                    mask_mod=mask_mod, seq_lengths=(query_length, key_length))


def _get_plan(rows: Any, node_index: torch.Tensor | None, node_distances: torch.Tensor | None,
              attention_mask: torch.Tensor | None, query: torch.Tensor, key: torch.Tensor,
              prompt_length: int | None) -> _Plan:
    """The plan of this forward: built by the first layer, found by identity by the others."""
    global _plan
    batch, _, query_length, _ = query.shape
    key_length = key.shape[2]
    num_nodes = rows.distances.shape[-1]
    shape = (batch, query_length, key_length, num_nodes, prompt_length, query.device)
    plan = _plan
    if (plan is not None and plan.shape == shape and node_index is not None and plan.node_index() is node_index
            and plan.attention_mask() is attention_mask and plan.distances() is node_distances):
        return plan
    device = query.device
    generated = num_nodes + 1
    _capacity.fit(batch, key_length, num_nodes + 2)
    query_codes = torch.zeros(_capacity.batch, _capacity.length, dtype=torch.int32, device=device)
    key_codes = torch.zeros(_capacity.batch, _capacity.length, dtype=torch.int32, device=device)
    query_codes[:batch, :query_length] = (rows.query_nodes + 1).to(torch.int32)
    key_codes[:batch, :key_length] = (rows.key_nodes + 1).to(torch.int32)
    key_rows = None
    if prompt_length is not None and key_length - 1 >= prompt_length:  # some query is generated (the last is)
        query_positions = torch.arange(key_length - query_length, key_length, device=device)
        key_positions = torch.arange(key_length, device=device)
        query_codes[:batch, :query_length].masked_fill_(query_positions >= prompt_length, generated)
        key_codes[:batch, :key_length].masked_fill_((key_positions >= prompt_length) & (rows.key_nodes < 0),
                                                     generated)
    else:
        key_rows = torch.zeros(_capacity.batch, _capacity.nodes, _capacity.length, dtype=torch.float32,
                               device=device)
        visual = rows.key_nodes >= 0  # (B, L_kv)
        gather = rows.key_nodes.clamp(min=0)[:, None, :].expand(batch, num_nodes, key_length)  # (B, K, L_kv)
        row_values = rows.distances.gather(2, gather) * visual[:, None, :]  # (B, K, L_kv): D[i, n(kv)]
        key_rows[:batch, 1 : num_nodes + 1, :key_length] = row_values
    valid = _key_validity(attention_mask, batch, query_length, key_length, device)
    block_mask, mask_buffers = None, ()
    if valid is not None:
        valid_buffer = torch.zeros(_capacity.batch, _capacity.length, dtype=torch.bool, device=device)
        valid_buffer[:batch, :key_length] = valid
        offset_buffer = torch.tensor([key_length - query_length], dtype=torch.int64, device=device)
        block_mask = _block_mask(valid, query_length, key_length, valid_buffer, offset_buffer)
        mask_buffers = (valid_buffer, offset_buffer)
    _plan = _Plan(_ref(node_index), _ref(attention_mask), shape, _ref(node_distances), query_codes, key_codes,
                  key_rows, block_mask, mask_buffers, generated)
    return _plan


def _bias_table(module: nn.Module, rows: Any, plan: _Plan, prompt_length: int | None) -> torch.Tensor:
    """(capacity batch, H, capacity codes, capacity codes) float32 node-pair bias of this layer."""
    negative_weight = rows.negative_weight.float()  # (H,)
    batch, num_nodes = rows.distances.shape[0], rows.distances.shape[-1]
    heads = negative_weight.shape[0]
    table = torch.zeros(_capacity.batch, heads, _capacity.nodes, _capacity.nodes, dtype=torch.float32,
                        device=rows.distances.device)
    # sanitize_distances zeroed the diagonal, so same-node pairs get 0 as D_hat says
    pair_bias = negative_weight[None, :, None, None] * rows.distances[:, None]  # (B, H, K, K)
    table[:batch, :, 1 : num_nodes + 1, 1 : num_nodes + 1] = pair_bias
    bias = getattr(module, "star_proj").bias
    if prompt_length is not None and bias is not None:
        # generated query (code K+1) on a prompt key (text 0 or a node 1..K): the authors' b_h
        table[:batch, :, plan.generated_code, : num_nodes + 1] = bias.float()[None, :, None]
    return table


def _compiled_flex() -> Callable[..., torch.Tensor]:
    global _compiled
    if _compiled is None:
        from torch.nn.attention.flex_attention import flex_attention

        _compiled = torch.compile(flex_attention, dynamic=True)
    return _compiled


def _mark_static(*tensors: torch.Tensor) -> None:
    """The captured buffers keep their capacity shapes in the compiled graph (everything else is dynamic)."""
    for tensor in tensors:
        torch._dynamo.mark_static(tensor)


def attention(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    scale: float,
    rows: Any,
    node_index: torch.Tensor | None,
    node_distances: torch.Tensor | None,
    prompt_length: int | None,
) -> torch.Tensor | None:
    """(B, H, L_q, D) STAR attention through FlexAttention, or None where it cannot (logged once):
    the mask is not causal & padding, or the first compile failed on this device."""
    plan = _get_plan(rows, node_index, node_distances, attention_mask, query, key, prompt_length)
    if plan.block_mask is None:
        log_fallback("an attention mask that is not causal & padding")
        return None
    query_codes, key_codes, key_rows = plan.query_codes, plan.key_codes, plan.key_rows
    if key_rows is not None:
        negative_weight = rows.negative_weight.float().contiguous()  # (H,)

        def score_mod(score, b, h, q_idx, kv_idx):
            return score + negative_weight[h] * key_rows[b, query_codes[b, q_idx], kv_idx]

        captured = (negative_weight, query_codes, key_rows)
    else:
        table = _bias_table(module, rows, plan, prompt_length)

        def score_mod(score, b, h, q_idx, kv_idx):
            return score + table[b, h, query_codes[b, q_idx], key_codes[b, kv_idx]]

        captured = (table, query_codes, key_codes)
    _mark_static(*captured, *plan.mask_buffers)
    state_key = (query.device.type, query.dtype)
    enable_gqa = query.shape[1] != key.shape[1]
    global kernel_calls
    kernel_calls += 1
    if _compile_state.get(state_key) == "ok":
        return _compiled_flex()(query, key, value, score_mod=score_mod, block_mask=plan.block_mask, scale=scale,
                                enable_gqa=enable_gqa)
    started = time.perf_counter()
    try:
        output = _compiled_flex()(query, key, value, score_mod=score_mod, block_mask=plan.block_mask, scale=scale,
                                  enable_gqa=enable_gqa)
    except Exception as error:  # noqa: BLE001 - any compile failure: fall back for the rest of the process
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0][:300]
        _compile_state[state_key] = f"FlexAttention failed on {state_key[0]} in {query.dtype}: {first_line}"
        log_fallback(_compile_state[state_key])
        return None
    _compile_state[state_key] = "ok"
    compile_seconds[state_key] = time.perf_counter() - started
    logger.info("star_flex: first call on %s in %s (compile) took %.1f s", state_key[0], query.dtype,
                compile_seconds[state_key])
    return output
