"""STAR-Att: zero weights equal stock Qwen2, fast path equals the reference, KV cache, bf16, masks."""
from __future__ import annotations

import math

import pytest
import torch
from transformers import DynamicCache, Qwen2Config, Qwen2ForCausalLM
from transformers.masking_utils import ALL_MASK_ATTENTION_FUNCTIONS
from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS

from tagavlm_plugin.star_attention import (
    MAX_NODE_DISTANCE_M,
    STAR_ATTR,
    STAR_EAGER,
    STAR_SDPA,
    TEXT_NODE,
    StarProjection,
    add_star_parameters,
    materialise_star_bias,
    register_star_attention,
    sanitize_distances,
    star_eager_attention_forward,
    star_projections,
    star_sdpa_attention_forward,
)

STAR_IMPLEMENTATIONS = (STAR_SDPA, STAR_EAGER)
VOCAB = 64
BATCH = 3
SEQ_LEN = 14
NUM_NODES = 4
PAD_LEFT = (0, 3, 5)  # left padding per row of the batch
BF16_LOGIT_TOLERANCE = 2e-2  # bf16 has 8 mantissa bits; measured error of both paths ~3e-3 on logits ~0.4


@pytest.fixture(autouse=True, scope="module")
def _registered() -> None:
    register_star_attention()


def tiny_config(attn_implementation: str = "sdpa", num_key_value_heads: int = 2) -> Qwen2Config:
    config = Qwen2Config(
        vocab_size=VOCAB,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=num_key_value_heads,
        max_position_embeddings=128,
    )
    config._attn_implementation = attn_implementation
    return config


def build_models(
    implementations: tuple[str, ...], init: str = "zero", std: float = 0.02, seed: int = 0, num_key_value_heads: int = 2
) -> dict[str, Qwen2ForCausalLM]:
    """Models with identical weights (stock + STAR), one per attention implementation, in eval mode."""
    torch.manual_seed(seed)
    base = Qwen2ForCausalLM(tiny_config(num_key_value_heads=num_key_value_heads)).eval()
    add_star_parameters(base, init=init, std=std)
    state = base.state_dict()
    models = {}
    for name in implementations:
        model = Qwen2ForCausalLM(tiny_config(name, num_key_value_heads)).eval()
        add_star_parameters(model)
        model.load_state_dict(state)
        models[name] = model
    return models


def left_padded_batch(seed: int = 1) -> dict[str, torch.Tensor]:
    """Token ids, attention mask, node_index (two or three image blocks per row) and distances."""
    generator = torch.Generator().manual_seed(seed)
    input_ids = torch.randint(1, VOCAB, (BATCH, SEQ_LEN), generator=generator)
    attention_mask = torch.ones(BATCH, SEQ_LEN, dtype=torch.long)
    node_index = torch.full((BATCH, SEQ_LEN), TEXT_NODE, dtype=torch.long)
    for row, pad in enumerate(PAD_LEFT):
        attention_mask[row, :pad] = 0
        input_ids[row, :pad] = 0
        start = pad + 1  # one text token, then blocks of 2 visual tokens per node
        for node in range(NUM_NODES - row % 2):
            if start + 2 > SEQ_LEN:
                break
            node_index[row, start : start + 2] = node
            start += 3  # a text separator between blocks
    distances = torch.rand(BATCH, NUM_NODES, NUM_NODES, generator=generator) * 10.0
    distances = (distances + distances.transpose(1, 2)) / 2
    distances.diagonal(dim1=1, dim2=2).zero_()
    position_ids = (attention_mask.cumsum(-1) - 1).clamp(min=0)
    return {
        "input_ids": input_ids,
        "attention_mask": attention_mask,
        "position_ids": position_ids,
        "node_index": node_index,
        "node_distances": distances,
    }


def valid_positions(attention_mask: torch.Tensor) -> torch.Tensor:
    return attention_mask.bool()


# ----------------------------------------------------------------------------------------- parameters


def test_add_star_parameters_creates_state_dict_entries_and_is_idempotent() -> None:
    model = Qwen2ForCausalLM(tiny_config())
    add_star_parameters(model, init="normal", std=0.5)
    state = model.state_dict()
    for layer in range(model.config.num_hidden_layers):
        weight = state[f"model.layers.{layer}.self_attn.{STAR_ATTR}.weight"]
        assert weight.shape == (model.config.num_attention_heads, 1)
        assert state[f"model.layers.{layer}.self_attn.{STAR_ATTR}.bias"].shape == (model.config.num_attention_heads,)
        assert weight.abs().sum() > 0
    before = [projection.weight.clone() for projection in star_projections(model)]
    add_star_parameters(model, init="zero")  # must not wipe existing (e.g. loaded) weights
    for old, projection in zip(before, star_projections(model)):
        assert torch.equal(old, projection.weight)


def test_zero_init_and_reset_parameters() -> None:
    model = Qwen2ForCausalLM(tiny_config())
    add_star_parameters(model.model)  # the bare Qwen2Model works too
    for projection in star_projections(model):
        assert isinstance(projection, StarProjection)
        assert not projection.weight.any() and not projection.bias.any()
        torch.nn.init.normal_(projection.weight)
        projection.reset_parameters()
        assert not projection.weight.any()


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="init"):
        StarProjection(4, init="uniform")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="decoder layers"):
        add_star_parameters(torch.nn.Linear(2, 2))
    with pytest.raises(AttributeError, match="add_star_parameters"):
        star_projections(Qwen2ForCausalLM(tiny_config()))


def test_registration_is_idempotent_and_includes_masks() -> None:
    register_star_attention()
    register_star_attention()
    for name in STAR_IMPLEMENTATIONS:
        assert name in ALL_ATTENTION_FUNCTIONS
        assert name in ALL_MASK_ATTENTION_FUNCTIONS._global_mapping


# ---------------------------------------------------------------------------------------- bias values


def test_sanitize_distances_is_finite_capped_and_zero_on_diagonal() -> None:
    raw = torch.tensor([[[3.0, math.inf, -2.0], [math.nan, 0.0, 5e6], [1.0, 2.0, 0.0]]], dtype=torch.float16)
    clean = sanitize_distances(raw)
    assert clean.dtype == torch.float32
    expected = torch.tensor(
        [[[0.0, MAX_NODE_DISTANCE_M, 0.0], [MAX_NODE_DISTANCE_M, 0.0, MAX_NODE_DISTANCE_M], [1.0, 2.0, 0.0]]]
    )
    assert torch.equal(clean, expected)
    assert torch.isinf(raw).any()  # the caller's tensor is not modified


def test_materialised_bias_follows_the_definition() -> None:
    nodes = torch.tensor([[TEXT_NODE, 0, 0, 1, TEXT_NODE, 2]])
    distances = torch.tensor([[[0.0, 2.0, 7.0], [2.0, 0.0, 3.0], [7.0, 3.0, 0.0]]])
    module = _Attention(2, 1)
    weight = torch.tensor([0.5, -1.0])
    with torch.no_grad():
        module.star_proj.weight[:, 0] = weight
    states = torch.zeros(1, 2, 6, 8)  # (B, H, L, D): only the shapes matter
    bias = materialise_star_bias(module, states, states[:, :1], nodes, distances)
    assert bias is not None and bias.shape == (1, 2, 6, 6)
    d_hat = torch.zeros(6, 6)
    for p, node_p in enumerate(nodes[0].tolist()):
        for q, node_q in enumerate(nodes[0].tolist()):
            if node_p >= 0 and node_q >= 0 and node_p != node_q:
                d_hat[p, q] = distances[0, node_p, node_q]
    assert d_hat[1, 3] == 2.0 and d_hat[1, 2] == 0.0 and d_hat[0, 3] == 0.0
    for head in range(2):
        assert torch.equal(bias[0, head], -weight[head] * d_hat)


# --------------------------------------------------------------------------------- whole-model checks


@pytest.mark.parametrize("grad_enabled", [False, True], ids=["no_grad", "grad"])
def test_zero_weights_equal_stock_qwen2(grad_enabled: bool) -> None:
    models = build_models(("sdpa", *STAR_IMPLEMENTATIONS))
    batch = left_padded_batch()
    valid = valid_positions(batch["attention_mask"])
    with torch.set_grad_enabled(grad_enabled):
        stock = models["sdpa"](**{k: v for k, v in batch.items() if not k.startswith("node")}).logits
        for name in STAR_IMPLEMENTATIONS:
            logits = models[name](**batch).logits
            difference = (logits - stock)[valid].abs().max().item()
            assert difference <= 1e-6, f"{name}: max |logits - stock| = {difference}"
            if not grad_enabled:  # zero weights short-circuit to transformers' sdpa: identical
                assert torch.equal(logits, stock), name


def test_zero_init_weights_receive_gradients() -> None:
    model = build_models((STAR_SDPA,))[STAR_SDPA]
    batch = left_padded_batch()
    model(**batch).logits[valid_positions(batch["attention_mask"])].pow(2).mean().backward()
    for projection in star_projections(model):
        assert projection.weight.grad is not None and projection.weight.grad.abs().sum() > 0


def test_nonzero_bias_changes_visual_rows_but_not_text_only_input() -> None:
    models = build_models(("sdpa", STAR_SDPA), init="normal", std=0.5)
    batch = left_padded_batch()
    plain = {k: v for k, v in batch.items() if not k.startswith("node")}
    with torch.no_grad():
        stock = models["sdpa"](**plain).logits
        star = models[STAR_SDPA](**batch).logits
        text_only = models[STAR_SDPA](**{**batch, "node_index": torch.full_like(batch["node_index"], TEXT_NODE)}).logits
    valid = valid_positions(batch["attention_mask"])
    assert (star - stock)[valid].abs().max() > 1e-3
    assert (text_only - stock)[valid].abs().max() <= 1e-5


@pytest.mark.parametrize("num_key_value_heads", [2, 4], ids=["gqa", "mha"])
def test_fast_path_equals_reference_logits_and_gradients(num_key_value_heads: int) -> None:
    models = build_models(STAR_IMPLEMENTATIONS, init="normal", std=0.5, num_key_value_heads=num_key_value_heads)
    batch = left_padded_batch()
    valid = valid_positions(batch["attention_mask"])
    logits, gradients = {}, {}
    for name, model in models.items():
        output = model(**batch).logits  # (B, L, V)
        output[valid].pow(2).mean().backward()
        logits[name] = output.detach()
        gradients[name] = torch.stack([p.weight.grad[:, 0] for p in star_projections(model)])  # (layers, H)
    assert (logits[STAR_SDPA] - logits[STAR_EAGER]).abs().max().item() <= 1e-5
    assert gradients[STAR_EAGER].abs().max() > 0
    assert (gradients[STAR_SDPA] - gradients[STAR_EAGER]).abs().max().item() <= 1e-5


def test_padding_is_really_masked() -> None:
    """A padded row equals the same row run alone, whatever the pad tokens are (mask entry registered)."""
    models = build_models(STAR_IMPLEMENTATIONS, init="normal", std=0.5)
    batch = left_padded_batch()
    row, pad = 2, PAD_LEFT[2]
    for name, model in models.items():
        with torch.no_grad():
            batched = model(**batch).logits[row, pad:]
            other_pads = dict(batch, input_ids=batch["input_ids"].clone())
            other_pads["input_ids"][row, :pad] = VOCAB - 1
            repadded = model(**other_pads).logits[row, pad:]
            alone = model(
                input_ids=batch["input_ids"][row : row + 1, pad:],
                node_index=batch["node_index"][row : row + 1, pad:],
                node_distances=batch["node_distances"][row : row + 1],
            ).logits[0]
        assert (batched - repadded).abs().max().item() <= 1e-5, name
        assert (batched - alone).abs().max().item() <= 1e-5, name


def greedy_decode(model: Qwen2ForCausalLM, batch: dict[str, torch.Tensor], steps: int, use_cache: bool) -> torch.Tensor:
    """Greedy tokens (B, steps); the generated tokens are text (beyond node_index's length)."""
    input_ids, attention_mask = batch["input_ids"], batch["attention_mask"]
    star = {"node_index": batch["node_index"], "node_distances": batch["node_distances"]}
    cache = DynamicCache(config=model.config) if use_cache else None
    new_tokens: list[torch.Tensor] = []
    step_ids = input_ids
    for _ in range(steps):
        position_ids = (attention_mask.cumsum(-1) - 1).clamp(min=0)
        if use_cache:
            position_ids = position_ids[:, -step_ids.shape[1] :]
            output = model(
                input_ids=step_ids,
                attention_mask=attention_mask,
                position_ids=position_ids,
                cache=cache,
                use_cache=True,
                **star,
            )
        else:
            output = model(
                input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids, use_cache=False, **star
            )
        token = output.logits[:, -1].argmax(-1, keepdim=True)  # (B, 1)
        new_tokens.append(token)
        input_ids = torch.cat([input_ids, token], dim=1)
        attention_mask = torch.cat([attention_mask, torch.ones_like(token)], dim=1)
        step_ids = token
    return torch.cat(new_tokens, dim=1)


@pytest.mark.parametrize("name", STAR_IMPLEMENTATIONS)
def test_cached_and_uncached_greedy_decoding_agree(name: str) -> None:
    model = build_models((name,), init="normal", std=0.5)[name]
    batch = left_padded_batch()
    with torch.no_grad():
        cached = greedy_decode(model, batch, steps=6, use_cache=True)
        uncached = greedy_decode(model, batch, steps=6, use_cache=False)
    assert torch.equal(cached, uncached)


@pytest.mark.parametrize("name", STAR_IMPLEMENTATIONS)
def test_chunked_prefill_with_cache_equals_full_prefill(name: str) -> None:
    """Queries of a later chunk map to key positions L_kv - L_q + i, visual rows included."""
    model = build_models((name,), init="normal", std=0.5)[name]
    batch = left_padded_batch()
    split = 8  # the second chunk still holds visual tokens of every row
    assert (batch["node_index"][:, split:] >= 0).any(dim=1).all()
    star = {"node_index": batch["node_index"], "node_distances": batch["node_distances"]}
    with torch.no_grad():
        full = model(**batch).logits
        cache = DynamicCache(config=model.config)
        model(
            input_ids=batch["input_ids"][:, :split],
            attention_mask=batch["attention_mask"][:, :split],
            position_ids=batch["position_ids"][:, :split],
            node_index=batch["node_index"][:, :split],
            node_distances=batch["node_distances"],
            cache=cache,
            use_cache=True,
        )
        second = model(
            input_ids=batch["input_ids"][:, split:],
            attention_mask=batch["attention_mask"],
            position_ids=batch["position_ids"][:, split:],
            cache=cache,
            use_cache=True,
            **star,
        ).logits
    valid = valid_positions(batch["attention_mask"])[:, split:]
    assert (second - full[:, split:])[valid].abs().max().item() <= 1e-5


def test_bf16_with_unreachable_distances_stays_finite() -> None:
    models = build_models(STAR_IMPLEMENTATIONS, init="normal", std=0.5)
    batch = left_padded_batch()
    batch["node_distances"][:, 0, 1:] = math.inf
    batch["node_distances"][:, 1:, 0] = math.inf
    batch["node_distances"][0, 2, 3] = math.nan
    valid = valid_positions(batch["attention_mask"])
    with torch.no_grad():
        reference_fp32 = models[STAR_EAGER](**batch).logits  # (B, L, V)
    for name, model in models.items():
        model = model.to(torch.bfloat16)
        output = model(**batch).logits
        output[valid].float().pow(2).mean().backward()
        assert torch.isfinite(output).all(), name
        assert (output.float() - reference_fp32)[valid].abs().max().item() <= BF16_LOGIT_TOLERANCE, name
        for projection in star_projections(model):
            assert torch.isfinite(projection.weight.grad).all(), name


# ------------------------------------------------------------------------------ function-level checks


class _Attention(torch.nn.Module):
    """The attributes transformers' attention functions read from a Qwen2Attention module."""

    def __init__(self, num_heads: int, num_kv_heads: int) -> None:
        super().__init__()
        self.num_key_value_groups = num_heads // num_kv_heads
        self.is_causal = True
        self.layer_idx = 0
        self.star_proj = StarProjection(num_heads, init="normal", std=0.5)


def _random_inputs(batch: int, heads: int, kv_heads: int, query_length: int, key_length: int, dim: int = 16):
    generator = torch.Generator().manual_seed(3)
    query = torch.randn(batch, heads, query_length, dim, generator=generator)
    key = torch.randn(batch, kv_heads, key_length, dim, generator=generator)
    value = torch.randn(batch, kv_heads, key_length, dim, generator=generator)
    node_index = torch.randint(TEXT_NODE, NUM_NODES, (batch, key_length - 2), generator=generator)
    distances = torch.rand(batch, NUM_NODES, NUM_NODES, generator=generator) * 20
    return query, key, value, node_index, distances


@pytest.mark.parametrize("mask_kind", ["causal_none", "bool", "float"])
def test_functions_agree_on_masks_and_cache_offsets(mask_kind: str) -> None:
    """Queries in the middle of the sequence (cache offset), node_index shorter than the keys."""
    module = _Attention(4, 2)
    query_length, key_length = (9, 9) if mask_kind == "causal_none" else (5, 12)
    query, key, value, node_index, distances = _random_inputs(2, 4, 2, query_length, key_length)
    mask = None
    if mask_kind != "causal_none":
        offset = key_length - query_length
        allowed = torch.arange(query_length)[:, None] + offset >= torch.arange(key_length)[None, :]  # (L_q, L_kv)
        allowed = allowed[None, None].expand(2, 1, query_length, key_length).clone()
        allowed[1, :, :, :3] = False  # left padding of row 1
        mask = allowed if mask_kind == "bool" else torch.zeros(allowed.shape).masked_fill(~allowed, -1e9)
    kwargs = dict(scaling=0.25, node_index=node_index, node_distances=distances)
    fast, none_fast = star_sdpa_attention_forward(module, query, key, value, mask, **kwargs)
    reference, _ = star_eager_attention_forward(module, query, key, value, mask, **kwargs)
    assert none_fast is None
    assert fast.shape == (2, query_length, 4, 16)
    assert (fast - reference).abs().max().item() <= 1e-5


def test_text_only_prompt_without_nodes_is_plain_sdpa() -> None:
    module = _Attention(4, 2)
    query, key, value, _, _ = _random_inputs(2, 4, 2, 6, 6)
    star = dict(node_index=torch.full((2, 6), TEXT_NODE), node_distances=torch.zeros(2, 0, 0))
    plain, _ = star_sdpa_attention_forward(module, query, key, value, None)
    for function in (star_sdpa_attention_forward, star_eager_attention_forward):
        assert torch.equal(function(module, query, key, value, None, **star)[0], plain)


def test_dropout_argument_is_applied() -> None:
    module = _Attention(4, 4)
    query, key, value, node_index, distances = _random_inputs(1, 4, 4, 8, 8)
    kwargs = dict(node_index=node_index, node_distances=distances)
    plain, _ = star_sdpa_attention_forward(module, query, key, value, None, **kwargs)
    dropped, _ = star_sdpa_attention_forward(module, query, key, value, None, dropout=0.5, **kwargs)
    assert torch.isfinite(dropped).all()
    assert (plain - dropped).abs().max() > 1e-3


def test_bad_star_inputs_raise_named_errors() -> None:
    module = _Attention(4, 2)
    query, key, value, node_index, distances = _random_inputs(2, 4, 2, 6, 6)
    with pytest.raises(ValueError, match="node_index values"):
        star_sdpa_attention_forward(
            module, query, key, value, None, node_index=node_index + NUM_NODES, node_distances=distances
        )
    with pytest.raises(ValueError, match="node_distances must be"):
        star_sdpa_attention_forward(
            module, query, key, value, None, node_index=node_index, node_distances=distances[:, :2]
        )
    with pytest.raises(ValueError, match="node_index covers"):
        long_index = torch.zeros(2, 7, dtype=torch.long)
        star_sdpa_attention_forward(module, query, key, value, None, node_index=long_index, node_distances=distances)
    del module.star_proj
    with pytest.raises(AttributeError, match="add_star_parameters"):
        star_eager_attention_forward(module, query, key, value, None, node_index=node_index, node_distances=distances)
