"""STAR-Att: Spatial Topology Aware Residual attention as registered transformers attention functions.

Every self-attention layer of the LLM adds a learnable per-head bias computed from the distance
matrix of the topological map, expanded from nodes to tokens::

    S[h, p, q] = q_p . k_q / sqrt(d) + star_proj_h(-D_hat[p, q])
    D_hat[p, q] = D[n(p), n(q)]  if p and q are visual tokens of *different* nodes, else 0

where ``n(p)`` is the node column of token ``p`` (``-1`` for text) and ``star_proj`` is a per-layer
``nn.Linear(1, num_heads)``. Its bias term ``b_h`` is added to every score of a row alike (the
``Linear`` is applied to the whole ``D_hat``, zeros included, as the authors do), so it cannot change
the softmax: only ``-w_h * D_hat`` is computed, and ``b`` is kept for checkpoint compatibility.

Three attention functions are registered with transformers (``register_star_attention``) and chosen
with ``attn_implementation=``:

* ``"star_sdpa"`` (fast, exact): the bias ``-w_h * D[n(p), n(q)]`` is the dot product of a query-side
  row ``-w_h * D[n(p), :]`` (K numbers) and a key-side one-hot of ``n(q)``. Appending those K
  dimensions to q and k lets one fused SDPA call compute ``QK^T + bias`` without ever building a
  per-head L x L tensor; V is zero-padded to the same width so the fused kernels still dispatch
  (with a V narrower than q/k, PyTorch falls back to the O(L^2)-memory math kernel).
* ``"star_flex"`` (exact, no extra width): FlexAttention with the bias as a ``score_mod`` gathering from
  a per-head node-pair table, the causal/padding mask as a ``BlockMask`` (``star_flex.py``); falls back
  to ``star_sdpa`` where FlexAttention cannot run (logged once).
* ``"star_eager"`` (reference): materialises the (B, H, L, L) bias and does the attention by hand.

The extra forward kwargs ``node_index`` (B, L_node) and ``node_distances`` (B, K, K) flow from the
top-level model ``forward(**kwargs)`` down to these functions. Without them, or with all STAR
weights zero and no gradient wanted, every function is exactly transformers' ``sdpa``.

**The authors' decode-time bias** (``star_prompt_length``, off unless passed). Their attention keeps
the prompt's (L, L) bias and, while decoding, adds its row 0 to each new query: row 0 is a text
token, so that is ``b_h`` on every prompt key and 0 on the generated keys. Unlike ``b_h`` on a
whole row, this changes the softmax from the second generated token on. Given the expanded prompt
length P, queries at positions >= P get ``b_h`` on keys < P (a small (1, H, L_q, L_kv) float mask:
decoding runs few queries at a time). We leave it off by default: a generated token is text and has
no spatial relation; the authors' compatibility profile turns it on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.masking_utils import AttentionMaskInterface, sdpa_mask

STAR_ATTR = "star_proj"
"""Attribute of each decoder layer's ``self_attn`` module that holds its ``StarProjection``."""
STAR_SDPA = "star_sdpa"
"""``attn_implementation`` name of the fast, exact path (bias folded into extra q/k dimensions)."""
STAR_FLEX = "star_flex"
"""``attn_implementation`` name of the FlexAttention path (bias as a compiled ``score_mod``; ``star_flex.py``)."""
STAR_EAGER = "star_eager"
"""``attn_implementation`` name of the reference path (materialised (B, H, L, L) bias)."""
TEXT_NODE = -1
"""``node_index`` value of a token that is not part of any node image (text, padding, generated)."""
MAX_NODE_DISTANCE_M = 1000.0
"""Finite stand-in, in metres, for unreachable (inf/NaN) or absurdly large node distances. It is far
above any indoor Matterport3D path (tens of metres), so such pairs get the strongest bias while
``w * distance`` stays representable in fp16 (max 65504) for any plausible weight."""
HEAD_DIM_ALIGNMENT = 8
"""Fused SDPA kernels want head dims that are multiples of 8; the extended q/k/v width is padded up."""

StarInit = Literal["zero", "normal"]


class StarProjection(nn.Linear):
    """``nn.Linear(1, num_heads)`` applied to ``-D_hat``; remembers how it wants to be initialised.

    It is a plain ``nn.Linear`` in ``state_dict`` (``weight`` (H, 1), ``bias`` (H,)). Remembering the
    init matters because transformers' generic ``_init_weights`` would draw any missing ``nn.Linear``
    from N(0, initializer_range) when loading a checkpoint without STAR tensors; a model's
    ``_init_weights`` should call ``reset_parameters()`` on instances of this class instead, so a
    base checkpoint starts from exactly zero STAR weights.
    """

    def __init__(
        self,
        num_heads: int,
        init: StarInit = "zero",
        std: float = 0.02,
        device: torch.device | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        if init not in ("zero", "normal"):
            raise ValueError(f"STAR init must be 'zero' or 'normal', got init={init!r}")
        if std < 0:
            raise ValueError(f"STAR init std must be >= 0, got std={std}")
        self.star_init: StarInit = init
        self.star_std = float(std)
        super().__init__(1, num_heads, bias=True, device=device, dtype=dtype)

    def reset_parameters(self) -> None:
        """Zero weights (the model equals its base exactly) or N(0, std) as the authors did; bias 0."""
        if self.star_init == "normal":
            nn.init.normal_(self.weight, mean=0.0, std=self.star_std)
        else:
            nn.init.zeros_(self.weight)
        nn.init.zeros_(self.bias)


def _decoder_layers(language_model: nn.Module) -> nn.ModuleList:
    """The decoder layers of a Qwen2-style model (``Qwen2Model.layers``), given the model or its LM head wrapper."""
    wrapped = (getattr(language_model, "model", None), getattr(language_model, "language_model", None))
    for candidate in (language_model, *wrapped):
        layers = getattr(candidate, "layers", None)
        if (
            isinstance(layers, nn.ModuleList)
            and len(layers) > 0
            and all(hasattr(layer, "self_attn") for layer in layers)
        ):
            return layers
    raise TypeError(
        f"{type(language_model).__name__} has no decoder layers with `self_attn` at `.layers`, `.model.layers` "
        "or `.language_model.layers`; pass the Qwen2 language model (Qwen2Model or Qwen2ForCausalLM)"
    )


def _num_attention_heads(attention: nn.Module) -> int:
    config = getattr(attention, "config", None)
    if config is not None and getattr(config, "num_attention_heads", None):
        return int(config.num_attention_heads)
    return attention.q_proj.out_features // attention.head_dim


def add_star_parameters(language_model: nn.Module, init: StarInit = "zero", std: float = 0.02) -> None:
    """Attach a ``StarProjection`` as ``self_attn.star_proj`` to every decoder layer.

    Call it when the model is built so the parameters are in ``state_dict`` (saved, loaded, trained).
    Layers that already have one are left untouched, so calling it again (e.g. after loading a
    checkpoint) never wipes trained weights.
    """
    for layer in _decoder_layers(language_model):
        attention = layer.self_attn
        if isinstance(getattr(attention, STAR_ATTR, None), nn.Linear):
            continue
        reference = attention.q_proj.weight  # STAR weights live with the layer's own weights
        projection = StarProjection(
            _num_attention_heads(attention), init=init, std=std, device=reference.device, dtype=reference.dtype
        )
        setattr(attention, STAR_ATTR, projection)


def star_projections(language_model: nn.Module) -> list[nn.Linear]:
    """The per-layer STAR projections in layer order (e.g. for an optimizer parameter group)."""
    projections = [getattr(layer.self_attn, STAR_ATTR, None) for layer in _decoder_layers(language_model)]
    missing = [index for index, projection in enumerate(projections) if projection is None]
    if missing:
        raise AttributeError(f"decoder layers {missing} have no self_attn.{STAR_ATTR}; call add_star_parameters first")
    return projections  # type: ignore[return-value]


def sanitize_distances(node_distances: torch.Tensor, cap: float = MAX_NODE_DISTANCE_M) -> torch.Tensor:
    """Float32 copy of (B, K, K) distances that is finite, in ``[0, cap]``, and 0 on the diagonal.

    Unreachable pairs arrive as inf (or NaN); left as is they turn the bias, then the softmax, into
    NaN, and even a large finite value overflows fp16. They become ``cap``. Negative values are not
    distances and are clamped to 0. The diagonal is forced to 0 because D_hat is 0 for same-node
    pairs by definition, so both attention paths honour it whatever the caller passes.
    """
    distances = torch.nan_to_num(node_distances.to(torch.float32), nan=cap, posinf=cap, neginf=0.0)
    distances = distances.clamp(min=0.0, max=cap)  # (B, K, K)
    num_nodes = distances.shape[-1]
    diagonal = torch.eye(num_nodes, dtype=torch.bool, device=distances.device)  # (K, K)
    return distances.masked_fill(diagonal, 0.0)


@dataclass(frozen=True)
class _StarRows:
    """Per-call STAR inputs, already aligned to the query and key positions of this attention call."""

    negative_weight: torch.Tensor
    """(H,) float: ``-w_h`` of this layer (the paper applies the Linear to ``-D_hat``)."""
    query_nodes: torch.Tensor
    """(B, L_q) long: node column of each query token, TEXT_NODE for text."""
    key_nodes: torch.Tensor
    """(B, L_kv) long: node column of each key token, TEXT_NODE for text."""
    distances: torch.Tensor
    """(B, K, K) float32: sanitised node distances."""


def _validate_node_index_values(node_index: torch.Tensor, num_nodes: int) -> None:
    """Value check (one host sync); done once per forward, in layer 0, not in every layer."""
    if node_index.numel() == 0:
        return
    low, high = int(node_index.min()), int(node_index.max())
    if low < TEXT_NODE or high >= num_nodes:
        raise ValueError(
            f"node_index values must lie in [{TEXT_NODE}, {num_nodes - 1}] (K={num_nodes} columns of node_distances), "
            f"got min {low}, max {high}"
        )


def _star_rows(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    node_index: torch.Tensor | None,
    node_distances: torch.Tensor | None,
) -> _StarRows | None:
    """Align node ids to this call's queries/keys, or None when the STAR bias is exactly zero.

    Keys cover positions 0..L_kv-1 of the sequence; query i is key position L_kv - L_q + i (KV-cache
    decoding appends queries at the end). Key positions at or beyond L_node are text: tokens decoded
    after the prompt get no bias row.
    """
    if node_index is None or node_distances is None:
        return None
    projection = getattr(module, STAR_ATTR, None)
    if not isinstance(projection, nn.Linear):
        raise AttributeError(
            f"{type(module).__name__} (layer {getattr(module, 'layer_idx', '?')}) has no `{STAR_ATTR}`; "
            "call tagavlm_plugin.star_attention.add_star_parameters(language_model) when building the model"
        )
    weight = projection.weight[:, 0]  # (H,)
    wants_gradient = torch.is_grad_enabled() and weight.requires_grad
    if not wants_gradient and not bool(weight.any()):
        return None  # zero weights: the bias is 0, so this is stock SDPA bit for bit

    batch, num_heads, query_length, _ = query.shape
    key_length = key.shape[2]
    if node_index.ndim != 2 or node_index.shape[0] != batch:
        raise ValueError(f"node_index must be (B={batch}, L_node), got shape {tuple(node_index.shape)}")
    if node_index.dtype.is_floating_point or node_index.dtype == torch.bool:
        raise ValueError(f"node_index must be an integer tensor, got dtype {node_index.dtype}")
    if (
        node_distances.ndim != 3
        or node_distances.shape[0] != batch
        or node_distances.shape[1] != node_distances.shape[2]
    ):
        raise ValueError(f"node_distances must be (B={batch}, K, K), got shape {tuple(node_distances.shape)}")
    if weight.shape[0] != num_heads:
        raise ValueError(f"{STAR_ATTR} has {weight.shape[0]} outputs but the attention has {num_heads} heads")
    node_length = node_index.shape[1]
    if node_length > key_length:
        raise ValueError(f"node_index covers {node_length} tokens but the attention sees only {key_length} keys")
    num_nodes = node_distances.shape[-1]
    if getattr(module, "layer_idx", 0) == 0:
        _validate_node_index_values(node_index, num_nodes)
    if num_nodes == 0:
        return None  # a text-only prompt: no node, no bias

    query_start = key_length - query_length
    if query_start >= node_length:
        return None  # every query is text (e.g. a decoding step): all bias rows are 0
    key_nodes = torch.full((batch, key_length), TEXT_NODE, dtype=torch.long, device=query.device)  # (B, L_kv)
    key_nodes[:, :node_length] = node_index.to(device=query.device, dtype=torch.long)
    return _StarRows(
        negative_weight=-weight,
        query_nodes=key_nodes[:, query_start:],  # (B, L_q)
        key_nodes=key_nodes,
        distances=sanitize_distances(node_distances.to(query.device)),
    )


def _query_distance_rows(rows: _StarRows) -> torch.Tensor:
    """(B, L_q, K) float32: ``D[n(p), :]`` for visual queries, 0 for text queries."""
    batch, query_length = rows.query_nodes.shape
    num_nodes = rows.distances.shape[-1]
    gather_index = rows.query_nodes.clamp(min=0)[..., None].expand(batch, query_length, num_nodes)  # (B, L_q, K)
    distance_rows = rows.distances.gather(1, gather_index)  # (B, L_q, K)
    return distance_rows * (rows.query_nodes >= 0)[..., None]


def _bias_from_rows(rows: _StarRows, dtype: torch.dtype) -> torch.Tensor:
    """(B, H, L_q, L_kv) bias ``-w_h * D_hat[p, q]`` built directly from the definition (reference)."""
    batch, query_length = rows.query_nodes.shape
    query_nodes = rows.query_nodes[:, :, None]  # (B, L_q, 1)
    key_nodes = rows.key_nodes[:, None, :]  # (B, 1, L_kv)
    different_visual = (query_nodes >= 0) & (key_nodes >= 0) & (query_nodes != key_nodes)  # (B, L_q, L_kv)
    batch_index = torch.arange(batch, device=query_nodes.device)[:, None, None]  # (B, 1, 1)
    pair_distances = rows.distances[batch_index, query_nodes.clamp(min=0), key_nodes.clamp(min=0)]  # (B, L_q, L_kv)
    distance_hat = pair_distances * different_visual  # (B, L_q, L_kv)
    bias = rows.negative_weight[None, :, None, None] * distance_hat[:, None]  # (B, H, L_q, L_kv)
    return bias.to(dtype)


def materialise_star_bias(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    node_index: torch.Tensor | None,
    node_distances: torch.Tensor | None,
) -> torch.Tensor | None:
    """The (B, H, L_q, L_kv) STAR bias of one layer for these queries/keys, or None where it is zero.

    What ``"star_eager"`` adds to the scores; for inspection, plots, and the materialised baseline of
    ``benchmarks/star_attention.py``. Costs B * H * L_q * L_kv numbers: not for long prompts.
    """
    rows = _star_rows(module, query, key, node_index, node_distances)
    return None if rows is None else _bias_from_rows(rows, query.dtype)


def _repeat_kv(states: torch.Tensor, groups: int) -> torch.Tensor:
    """(B, H_kv, L, D) -> (B, H_kv * groups, L, D), each kv head serving ``groups`` query heads."""
    if groups == 1:
        return states
    batch, kv_heads, length, dim = states.shape
    expanded = states[:, :, None].expand(batch, kv_heads, groups, length, dim)
    return expanded.reshape(batch, kv_heads * groups, length, dim)


def _extend(base: torch.Tensor, extra: torch.Tensor | None, width: int) -> torch.Tensor:
    """(..., D) base and (..., K) extra written into one zero-filled (..., width) tensor.

    One allocation instead of pad + cat temporaries; gradients flow to both through the slice copies.
    """
    extended = base.new_zeros(*base.shape[:-1], width)  # (..., width)
    head_dim = base.shape[-1]
    extended[..., :head_dim] = base
    if extra is not None:
        extended[..., head_dim : head_dim + extra.shape[-1]] = extra
    return extended


def _resolve_causal(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    is_causal: bool | None,
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Mirror transformers' sdpa ``is_causal`` rules, including its static-cache key crop.

    A mask of None with several queries means "plain causal" (transformers skipped building it);
    with more keys than queries that only happens on a pre-allocated cache's prefill, whose extra
    key slots are empty, so they are cropped exactly like ``sdpa_attention_forward`` does.
    """
    query_length = query.shape[2]
    causal = is_causal if is_causal is not None else getattr(module, "is_causal", True)
    causal = bool(query_length > 1 and attention_mask is None and causal)
    if causal and key.shape[2] > query_length:
        key = key[:, :, :query_length]
        value = value[:, :, :query_length]
    return key, value, causal


def _decode_bias(
    module: nn.Module, query: torch.Tensor, key: torch.Tensor, prompt_length: int | None
) -> torch.Tensor | None:
    """(1, H, L_q, L_kv) float: ``b_h`` where a query at position >= ``prompt_length`` meets a key
    before it (the authors' decode-time bias, see the module docstring); None where it is all zero."""
    if prompt_length is None:
        return None
    projection = getattr(module, STAR_ATTR, None)
    if not isinstance(projection, nn.Linear) or projection.bias is None:
        return None
    query_length, key_length = query.shape[2], key.shape[2]
    query_positions = torch.arange(key_length - query_length, key_length, device=query.device)  # (L_q,)
    generated = query_positions >= prompt_length  # (L_q,)
    if not bool(generated.any()):
        return None
    prompt_keys = torch.arange(key_length, device=query.device) < prompt_length  # (L_kv,)
    where = (generated[:, None] & prompt_keys[None, :]).to(query.dtype)  # (L_q, L_kv)
    return projection.bias.to(query.dtype)[None, :, None, None] * where[None, None]  # (1, H, L_q, L_kv)


def _merge_additive(
    attention_mask: torch.Tensor | None, extra: torch.Tensor, causal: bool, query: torch.Tensor, key: torch.Tensor
) -> torch.Tensor:
    """``attention_mask`` (boolean = allowed keys, float = added, None + ``causal`` = upper-left causal as
    SDPA) as one float mask with ``extra`` added: (B or 1, H, L_q, L_kv)."""
    dtype = query.dtype
    if attention_mask is None:
        base = torch.zeros(1, 1, query.shape[2], key.shape[2], dtype=dtype, device=query.device)
        if causal:
            allowed = torch.ones(query.shape[2], key.shape[2], dtype=torch.bool, device=query.device).tril()
            base = base.masked_fill(~allowed, torch.finfo(dtype).min)
    elif attention_mask.dtype == torch.bool:
        base = torch.zeros(attention_mask.shape, dtype=dtype, device=query.device).masked_fill(
            ~attention_mask, torch.finfo(dtype).min
        )
    else:
        base = attention_mask.to(dtype)
    return base + extra


def _check_unsupported(kwargs: dict) -> None:
    if kwargs.get("softcap") is not None:
        raise ValueError("STAR attention does not support `softcap`")


def star_sdpa_attention_forward(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    is_causal: bool | None = None,
    node_index: torch.Tensor | None = None,
    node_distances: torch.Tensor | None = None,
    star_prompt_length: int | None = None,
    **kwargs,
) -> tuple[torch.Tensor, None]:
    """Fast exact STAR attention: one fused SDPA call on q/k/v extended by K (+ alignment) dims.

    query (B, H, L_q, D), key/value (B, H_kv, L_kv, D); returns ((B, L_q, H, D), None) like
    transformers' ``sdpa_attention_forward``, which it calls unchanged when the bias is zero.

    The extra key dims hold ``one_hot(n(q)) * sqrt-scale`` (i.e. ``1 / scaling``) rather than the
    query dims holding a pre-scaled q: q stays bit-identical to stock, the kernel keeps its own
    scaling, and the query-side numbers are ``-w_h * D`` exactly as large as a materialised bias,
    so fp16 cannot overflow where the materialised bias would not.
    """
    _check_unsupported(kwargs)
    kept_key, kept_value, causal = _resolve_causal(module, query, key, value, attention_mask, is_causal)
    decode_bias = _decode_bias(module, query, kept_key, star_prompt_length)
    if decode_bias is not None:
        attention_mask = _merge_additive(attention_mask, decode_bias, causal, query, kept_key)
        key, value, causal, is_causal = kept_key, kept_value, False, False
    rows = _star_rows(module, query, kept_key, node_index, node_distances)
    if rows is None:
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, is_causal=is_causal, **kwargs
        )
    key, value = kept_key, kept_value
    batch, num_heads, query_length, head_dim = query.shape
    kv_heads, key_length = key.shape[1], key.shape[2]
    scale = scaling if scaling is not None else 1.0 / math.sqrt(head_dim)
    num_nodes = rows.distances.shape[-1]
    pad = -(head_dim + num_nodes) % HEAD_DIM_ALIGNMENT

    distance_rows = _query_distance_rows(rows)  # (B, L_q, K)
    query_bias = rows.negative_weight[None, :, None, None] * distance_rows[:, None]  # (B, H, L_q, K)
    node_columns = torch.arange(num_nodes, device=query.device)  # (K,)
    key_one_hot = (rows.key_nodes[..., None] == node_columns).to(key.dtype) * (1.0 / scale)  # (B, L_kv, K)
    key_one_hot = key_one_hot[:, None].expand(batch, kv_heads, key_length, num_nodes)  # (B, H_kv, L_kv, K)

    width = head_dim + num_nodes + pad
    query_ext = _extend(query, query_bias, width)  # (B, H, L_q, D+K+pad)
    key_ext = _extend(key, key_one_hot, width)  # (B, H_kv, L_kv, D+K+pad)
    value_ext = _extend(value, None, width)  # (B, H_kv, L_kv, D+K+pad)

    sdpa_kwargs = {}
    groups = num_heads // kv_heads
    if groups > 1:
        if attention_mask is None:  # the condition under which transformers' sdpa uses enable_gqa on CUDA
            sdpa_kwargs["enable_gqa"] = True
        else:
            key_ext = _repeat_kv(key_ext, groups)  # (B, H, L_kv, D+K+pad)
            value_ext = _repeat_kv(value_ext, groups)  # (B, H, L_kv, D+K+pad)

    output = nn.functional.scaled_dot_product_attention(
        query_ext,
        key_ext,
        value_ext,
        attn_mask=attention_mask,
        dropout_p=dropout,
        scale=scale,
        is_causal=causal,
        **sdpa_kwargs,
    )  # (B, H, L_q, D+K+pad)
    del query_ext, key_ext, value_ext  # without autograd holding them, free before the output copy
    output = output[..., :head_dim]  # (B, H, L_q, D)
    return output.transpose(1, 2).contiguous(), None  # (B, L_q, H, D)


def star_eager_attention_forward(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    is_causal: bool | None = None,
    node_index: torch.Tensor | None = None,
    node_distances: torch.Tensor | None = None,
    star_prompt_length: int | None = None,
    **kwargs,
) -> tuple[torch.Tensor, None]:
    """Reference STAR attention: explicit scores + materialised (B, H, L_q, L_kv) bias + softmax.

    Written independently of the fast path (bias straight from the D_hat definition, attention by
    hand) so that comparing the two tests the folding trick. Matches SDPA conventions: boolean masks
    mark allowed keys, float masks are added, and a query row with no allowed key outputs zeros.
    """
    _check_unsupported(kwargs)
    kept_key, kept_value, causal = _resolve_causal(module, query, key, value, attention_mask, is_causal)
    decode_bias = _decode_bias(module, query, kept_key, star_prompt_length)
    if decode_bias is not None:
        attention_mask = _merge_additive(attention_mask, decode_bias, causal, query, kept_key)
        key, value, causal, is_causal = kept_key, kept_value, False, False
    rows = _star_rows(module, query, kept_key, node_index, node_distances)
    if rows is None:
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, is_causal=is_causal, **kwargs
        )
    key, value = kept_key, kept_value
    batch, num_heads, query_length, head_dim = query.shape
    key_length = key.shape[2]
    scale = scaling if scaling is not None else 1.0 / math.sqrt(head_dim)
    groups = num_heads // key.shape[1]
    key_states = _repeat_kv(key, groups)  # (B, H, L_kv, D)
    value_states = _repeat_kv(value, groups)  # (B, H, L_kv, D)

    scores = torch.matmul(query, key_states.transpose(2, 3)) * scale  # (B, H, L_q, L_kv)
    scores = scores + _bias_from_rows(rows, scores.dtype)  # (B, H, L_q, L_kv)
    allowed: torch.Tensor | None = None
    if causal:
        positions_q = torch.arange(query_length, device=query.device)[:, None]  # (L_q, 1)
        positions_k = torch.arange(key_length, device=query.device)[None, :]  # (1, L_kv)
        allowed = (positions_q >= positions_k)[None, None]  # (1, 1, L_q, L_kv), SDPA's upper-left causal
    elif attention_mask is not None and attention_mask.dtype == torch.bool:
        allowed = attention_mask  # (B, 1, L_q, L_kv)
    elif attention_mask is not None:
        scores = scores + attention_mask  # (B, H, L_q, L_kv)
    if allowed is not None:
        scores = scores.masked_fill(~allowed, torch.finfo(scores.dtype).min)
    probabilities = nn.functional.softmax(scores, dim=-1, dtype=torch.float32).to(query.dtype)  # (B, H, L_q, L_kv)
    if allowed is not None:
        probabilities = probabilities * allowed.any(dim=-1, keepdim=True)  # fully masked rows -> 0, as SDPA
    if dropout > 0.0:
        probabilities = nn.functional.dropout(probabilities, p=dropout, training=True)
    output = torch.matmul(probabilities, value_states)  # (B, H, L_q, D)
    return output.transpose(1, 2).contiguous(), None  # (B, L_q, H, D)


def star_flex_attention_forward(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    is_causal: bool | None = None,
    node_index: torch.Tensor | None = None,
    node_distances: torch.Tensor | None = None,
    star_prompt_length: int | None = None,
    **kwargs,
) -> tuple[torch.Tensor, None]:
    """STAR attention on FlexAttention: the bias as a compiled ``score_mod``, the mask as a ``BlockMask``.

    Same arguments and result as :func:`star_sdpa_attention_forward`, which it hands the call to where
    FlexAttention cannot run it (see :mod:`tagavlm_plugin.star_flex`: no compiler, a gradient on CPU,
    dropout, a float or non-causal mask), and transformers' ``sdpa`` where the bias is zero (text-only
    prompts, decoding steps without the authors' bias).
    """
    from . import star_flex

    _check_unsupported(kwargs)
    kept_key, kept_value, causal = _resolve_causal(module, query, key, value, attention_mask, is_causal)
    rows = _star_rows(module, query, kept_key, node_index, node_distances)
    fallback = star_flex.fallback_reason(module, query, kept_key, attention_mask, causal, dropout, rows,
                                         star_prompt_length)
    if fallback is not None:
        star_flex.log_fallback(fallback)
        return star_sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, is_causal=is_causal,
            node_index=node_index, node_distances=node_distances, star_prompt_length=star_prompt_length, **kwargs
        )
    scale = scaling if scaling is not None else 1.0 / math.sqrt(query.shape[-1])
    output = star_flex.attention(module, query, kept_key, kept_value, attention_mask, scale, rows, node_index,
                                 node_distances, star_prompt_length)
    if output is None:  # FlexAttention failed to compile here: logged once, star_sdpa from now on
        return star_sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, is_causal=is_causal,
            node_index=node_index, node_distances=node_distances, star_prompt_length=star_prompt_length, **kwargs
        )
    return output.transpose(1, 2).contiguous(), None  # (B, L_q, H, D)


STAR_AUTO = "auto"
STAR_CHOICES = (STAR_AUTO, STAR_SDPA, STAR_FLEX, STAR_EAGER)
"""What a user may ask for (``agent_options.attention``): a kernel, or ``auto``."""


def resolve_star_attention(choice: str, device: str | torch.device = "cpu", training: bool = False) -> str:
    """The STAR kernel for ``choice`` on ``device``: itself, or for ``"auto"`` the fastest exact one measured.

    ``auto`` is ``star_sdpa`` everywhere for now (docs/PERFORMANCE.md): on CPU inference it is 1.4-1.8x
    faster than ``star_flex`` at L = 1,024-4,096 (FlexAttention's CPU kernel alone costs 1.5x plain SDPA
    there, and it gathers every key's bias through a scalar loop); CPU training needs a backward, which
    FlexAttention lacks on CPU; on CUDA no measurement exists yet (``benchmarks/gpu_check.py`` times both
    at the Qwen2 layouts), and ``star_sdpa`` is the path whose fused-kernel dispatch has been checked.
    ``star_flex`` uses a fraction of the memory (1.0x plain vs 1.9x): ask for it by name where that matters.
    """
    if choice not in STAR_CHOICES:
        raise ValueError(f"STAR attention {choice!r} is not one of {list(STAR_CHOICES)}")
    del device, training  # the measured rule is the same on every device and pass today
    return STAR_SDPA if choice == STAR_AUTO else choice


def register_star_attention() -> None:
    """Register ``"star_sdpa"``, ``"star_flex"`` and ``"star_eager"`` with transformers (idempotent).

    Each also gets an ``AttentionMaskInterface`` entry (transformers' boolean ``sdpa_mask``): for an
    unknown name transformers builds no mask at all, which silently drops padding. ``star_flex`` turns
    that mask into a ``BlockMask`` itself, once per forward (shared by all layers), so its fall-backs to
    SDPA get the mask they expect.
    """
    AttentionInterface.register(STAR_SDPA, star_sdpa_attention_forward)
    AttentionInterface.register(STAR_FLEX, star_flex_attention_forward)
    AttentionInterface.register(STAR_EAGER, star_eager_attention_forward)
    for name in (STAR_SDPA, STAR_FLEX, STAR_EAGER):
        AttentionMaskInterface.register(name, sdpa_mask)
