"""``star_flex`` (FlexAttention) equals the ``star_eager`` reference; its fall-backs; no recompile per length.

Every case uses the tiny model's head layout (4 query heads, 2 KV heads, head dim 16) and batch 1 or 2,
so the file shares a few compiled kernels (dynamo specialises batch 1; each new batch capacity is a graph).
Skipped, with the reason, where FlexAttention cannot run on this machine (no C++ compiler, old torch).
"""
from __future__ import annotations

import logging

import pytest
import torch
from torch import nn

from tagavlm_plugin import star_flex
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import TINY_IMAGE_TOKEN_ID, tiny_config
from tagavlm_plugin.star_attention import (
    STAR_EAGER,
    STAR_FLEX,
    STAR_SDPA,
    TEXT_NODE,
    StarProjection,
    register_star_attention,
    star_eager_attention_forward,
    star_flex_attention_forward,
)

HEADS, KV_HEADS, HEAD_DIM = 4, 2, 16
FP32_TOLERANCE = 1e-5
"""Outputs are averages of unit-scale values; measured differences are ~1e-6."""
IMG = TINY_IMAGE_TOKEN_ID
flex_ran = False
"""Whether the last ``_both`` call ran the FlexAttention kernel (not a fall-back)."""


class _Attention(nn.Module):
    """The attributes the attention functions read from a Qwen2Attention module."""

    def __init__(self, heads: int = HEADS, seed: int = 0) -> None:
        super().__init__()
        self.is_causal = True
        self.layer_idx = 0
        self.star_proj = StarProjection(heads, init="normal", std=0.5)
        generator = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            self.star_proj.weight.copy_(torch.randn(heads, 1, generator=generator) * 0.5)
            self.star_proj.bias.copy_(torch.randn(heads, generator=generator))


def _flex_runs_here() -> str | None:
    """None where a tiny star_flex call compiles and runs here, else why not."""
    reason = star_flex.unavailable_reason(torch.device("cpu"))
    if reason is not None:
        return reason
    query = key = value = torch.randn(1, HEADS, 8, HEAD_DIM)
    node_index = torch.tensor([[TEXT_NODE, 0, 0, 1, 1, TEXT_NODE, 2, 2]])
    with torch.no_grad():
        star_flex.attention(_Attention(), query, key[:, :KV_HEADS], value[:, :KV_HEADS], None, HEAD_DIM**-0.5,
                            _rows(query, key, node_index), node_index, None, None)
    state = star_flex._compile_state.get(("cpu", torch.float32))
    return None if state == "ok" else state


def _rows(query, key, node_index):
    from tagavlm_plugin.star_attention import _star_rows

    return _star_rows(_Attention(), query, key, node_index, torch.rand(node_index.shape[0], 3, 3) * 10)


@pytest.fixture(scope="module")
def flex() -> None:
    register_star_attention()
    reason = _flex_runs_here()
    if reason is not None:
        pytest.skip(f"FlexAttention cannot run here: {reason}")


def _layout(batch: int, length: int, nodes: list[int], pads: list[int], tokens_per_node: int,
            seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """node_index (B, L) with ``nodes[b]`` contiguous blocks per row after ``pads[b]`` left-padding tokens,
    symmetric distances (B, K, K), and the boolean (B, 1, L, L) causal & padding mask (None without padding)."""
    generator = torch.Generator().manual_seed(seed)
    num_nodes = max(nodes)
    node_index = torch.full((batch, length), TEXT_NODE, dtype=torch.long)
    for row in range(batch):
        start = pads[row] + 3  # some text first
        for node in range(nodes[row]):
            assert start + tokens_per_node <= length, "layout does not fit"
            node_index[row, start : start + tokens_per_node] = node
            start += tokens_per_node + 2  # text between blocks
    distances = torch.rand(batch, num_nodes, num_nodes, generator=generator) * 20.0
    distances = (distances + distances.transpose(1, 2)) / 2
    mask = None
    if any(pads):
        keys = torch.ones(batch, length, dtype=torch.bool)
        for row, pad in enumerate(pads):
            keys[row, :pad] = False
        mask = torch.ones(length, length, dtype=torch.bool).tril()[None, None] & keys[:, None, None, :]
    return node_index, distances, mask


def _both(query, key, value, mask, node_index, distances, prompt_length=None, module=None):
    module = module if module is not None else _Attention(query.shape[1])
    module.num_key_value_groups = query.shape[1] // key.shape[1]  # read by transformers' sdpa (repeat_kv)
    star = {"node_index": node_index, "node_distances": distances, "star_prompt_length": prompt_length}
    global flex_ran
    calls = star_flex.kernel_calls
    with torch.no_grad():
        flex_out = star_flex_attention_forward(module, query, key, value, mask, **star)[0]
        eager_out = star_eager_attention_forward(module, query, key, value, mask, **star)[0]
    flex_ran = star_flex.kernel_calls > calls
    return flex_out, eager_out


CASES = {
    "text_only_row": (2, 300, [3, 0], [0, 0], 20),
    "one_node": (1, 300, [1], [0], 82),
    "43_nodes": (1, 600, [43], [0], 11),
    "left_padding": (2, 400, [4, 4], [0, 150], 30),
    "batch_of_two_different_node_counts": (2, 500, [2, 9], [60, 0], 40),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_star_flex_equals_star_eager_on_random_layouts(flex, case):
    batch, length, nodes, pads, per_node = CASES[case]
    node_index, distances, mask = _layout(batch, length, nodes, pads, per_node, seed=len(case))
    generator = torch.Generator().manual_seed(1)
    query = torch.randn(batch, HEADS, length, HEAD_DIM, generator=generator)
    key, value = (torch.randn(batch, KV_HEADS, length, HEAD_DIM, generator=generator) for _ in range(2))
    flex_out, eager_out = _both(query, key, value, mask, node_index, distances)
    valid = torch.ones(batch, length, dtype=torch.bool) if mask is None else mask[:, 0].any(dim=-1)  # (B, L)
    assert flex_ran
    assert (flex_out - eager_out)[valid].abs().max() <= FP32_TOLERANCE
    assert not flex_out[~valid].any(), "a query that sees no key outputs zeros, as SDPA"


def test_star_flex_equals_star_eager_without_gqa(flex):
    node_index, distances, _ = _layout(1, 300, [6], [0], 30, seed=3)
    query, key, value = (torch.randn(1, HEADS, 300, HEAD_DIM) for _ in range(3))
    flex_out, eager_out = _both(query, key, value, None, node_index, distances)
    assert flex_ran and (flex_out - eager_out).abs().max() <= FP32_TOLERANCE


def test_authors_decode_bias_on_queries_after_the_prompt(flex):
    """``star_prompt_length`` P: queries at positions >= P get b_h on the keys < P. Here one call holds the
    prompt and the generated tokens (a re-scored continuation), so the table's generated rows are used."""
    length, prompt = 400, 340
    node_index, distances, _ = _layout(2, prompt, [5, 3], [0, 0], 40, seed=5)
    query = torch.randn(2, HEADS, length, HEAD_DIM)
    key, value = (torch.randn(2, KV_HEADS, length, HEAD_DIM) for _ in range(2))
    flex_out, eager_out = _both(query, key, value, None, node_index, distances, prompt_length=prompt)
    assert flex_ran
    assert (flex_out - eager_out).abs().max() <= FP32_TOLERANCE
    without, _ = _both(query, key, value, None, node_index, distances)
    assert (flex_out - without)[:, prompt + 1 :].abs().max() > 1e-3, "the decode-time bias changes the softmax"


def test_decoding_step_with_cache_and_the_authors_bias_falls_back_exactly(flex):
    """A single new query (KV-cache decoding) goes to SDPA (the bias of a text query is zero, or the authors'
    small float mask): the same numbers as the reference, with and without ``star_prompt_length``."""
    length = 300
    node_index, distances, _ = _layout(1, 250, [4], [0], 50, seed=6)
    query = torch.randn(1, HEADS, 1, HEAD_DIM)
    key, value = (torch.randn(1, KV_HEADS, length, HEAD_DIM) for _ in range(2))
    mask = torch.ones(1, 1, 1, length, dtype=torch.bool)
    for prompt_length in (None, 250):
        flex_out, eager_out = _both(query, key, value, mask, node_index, distances, prompt_length=prompt_length)
        assert (flex_out - eager_out).abs().max() <= FP32_TOLERANCE


def test_a_second_prompt_length_does_not_recompile(flex):
    from torch._dynamo.utils import counters

    node_index, distances, _ = _layout(1, 700, [8], [0], 60, seed=7)
    inputs = [torch.randn(1, heads, 700, HEAD_DIM) for heads in (HEADS, KV_HEADS, KV_HEADS)]
    _both(*inputs, None, node_index, distances)  # compiled (or found) for batch 1
    graphs = counters["stats"]["unique_graphs"]
    for length in (513, 1000):
        node_index, distances, _ = _layout(1, length, [8], [0], 60, seed=length)
        inputs = [torch.randn(1, heads, length, HEAD_DIM) for heads in (HEADS, KV_HEADS, KV_HEADS)]
        flex_out, eager_out = _both(*inputs, None, node_index, distances)
        assert flex_ran and (flex_out - eager_out).abs().max() <= FP32_TOLERANCE
    assert counters["stats"]["unique_graphs"] == graphs, "a new prompt length recompiled FlexAttention"


def test_block_mask_is_built_once_per_forward_and_shared_by_layers(flex):
    node_index, distances, mask = _layout(2, 300, [3, 4], [0, 40], 30, seed=8)
    inputs = [torch.randn(2, heads, 300, HEAD_DIM) for heads in (HEADS, KV_HEADS, KV_HEADS)]
    _both(*inputs, mask, node_index, distances)
    first = star_flex._plan
    _both(*inputs, mask, node_index, distances, module=_Attention(seed=1))  # the next layer, same forward
    assert star_flex._plan is first
    _both(*inputs, mask.clone(), node_index.clone(), distances)  # the next forward
    assert star_flex._plan is not first


def test_cpu_training_falls_back_to_star_sdpa_and_says_so_once(flex, caplog):
    node_index, distances, _ = _layout(1, 200, [3], [0], 30, seed=9)
    module = _Attention()
    leaves = [torch.randn(1, heads, 200, HEAD_DIM, requires_grad=True) for heads in (HEADS, KV_HEADS, KV_HEADS)]
    star_flex._logged.discard("a gradient on CPU: FlexAttention has no CPU backward")
    with caplog.at_level(logging.WARNING, logger="tagavlm_plugin.star_flex"):
        for _ in range(2):
            output = star_flex_attention_forward(module, *leaves, None, node_index=node_index,
                                                 node_distances=distances)[0]
    reference = star_eager_attention_forward(module, *leaves, None, node_index=node_index, node_distances=distances)[0]
    gradients = torch.autograd.grad(output.sum(), [*leaves, module.star_proj.weight])
    expected = torch.autograd.grad(reference.sum(), [*leaves, module.star_proj.weight])
    for got, want in zip(gradients, expected):
        assert (got - want).abs().max() <= 1e-4
    messages = [record.getMessage() for record in caplog.records if "no CPU backward" in record.getMessage()]
    assert len(messages) == 1 and "star_sdpa" in messages[0]


def test_a_mask_that_is_not_causal_and_padding_falls_back_exactly(flex):
    node_index, distances, _ = _layout(1, 200, [3], [0], 30, seed=10)
    window = torch.ones(200, 200, dtype=torch.bool).tril() & ~torch.ones(200, 200, dtype=torch.bool).tril(-50)
    inputs = [torch.randn(1, heads, 200, HEAD_DIM) for heads in (HEADS, KV_HEADS, KV_HEADS)]
    flex_out, eager_out = _both(*inputs, window[None, None], node_index, distances)
    assert not flex_ran
    assert (flex_out - eager_out).abs().max() <= FP32_TOLERANCE


def test_without_a_compiler_star_flex_is_star_sdpa(monkeypatch, caplog):
    """No C++ compiler (or no FlexAttention): the same numbers via star_sdpa, and one log line naming why."""
    monkeypatch.setattr(star_flex.shutil, "which", lambda name: None)
    monkeypatch.setattr(star_flex, "_logged", set())
    node_index, distances, _ = _layout(1, 64, [2], [0], 20, seed=11)
    inputs = [torch.randn(1, heads, 64, HEAD_DIM) for heads in (HEADS, KV_HEADS, KV_HEADS)]
    with caplog.at_level(logging.WARNING, logger="tagavlm_plugin.star_flex"):
        flex_out, eager_out = _both(*inputs, None, node_index, distances)
    assert not flex_ran and (flex_out - eager_out).abs().max() <= FP32_TOLERANCE
    assert any("no C++ compiler" in record.getMessage() for record in caplog.records)


def test_whole_model_logits_equal_across_the_three_implementations(flex):
    """The tiny TagaVLM with non-zero STAR weights, a left-padded batch of 2 with 3 / 5 images of 17 tokens."""
    prompts = [[5, IMG, 6, IMG, 7, IMG, 8] + [9] * 200, [0, 0, 0, 10, IMG, IMG, 11, IMG, IMG, IMG, 12] + [13] * 196]
    input_ids = torch.tensor(prompts)
    attention_mask = (input_ids != 0).long()
    generator = torch.Generator().manual_seed(12)
    pixel_values = torch.randn(8, 3, 56, 56, generator=generator)
    distances = torch.zeros(2, 5, 5)
    distances[0, :3, :3] = torch.rand(3, 3, generator=generator) * 10
    distances[1] = torch.rand(5, 5, generator=generator) * 10
    distances = (distances + distances.transpose(1, 2)) / 2
    logits = {}
    calls = star_flex.kernel_calls
    for name in (STAR_SDPA, STAR_FLEX, STAR_EAGER):
        torch.manual_seed(0)
        model = TagaVLMForConditionalGeneration(tiny_config(pool_stride=2, star_attn_implementation=name,
                                                            star_init="normal", star_std=0.5)).eval()
        with torch.no_grad():
            out = model(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values,
                        node_distances=distances)
        logits[name] = out.logits
        valid = out.attention_mask.bool()
    assert star_flex.kernel_calls == calls + 2, "star_flex ran FlexAttention in both layers"
    assert logits[STAR_FLEX].shape[1] > 2 * star_flex.BLOCK_SIZE  # long enough for several blocks
    assert (logits[STAR_FLEX] - logits[STAR_EAGER])[valid].abs().max() <= 1e-4
    assert (logits[STAR_FLEX] - logits[STAR_SDPA])[valid].abs().max() <= 1e-4
    assert (logits[STAR_SDPA] - logits[STAR_EAGER])[valid].abs().max() <= 1e-4


def test_auto_is_the_measured_fastest_exact_kernel_and_agent_options_name_bad_choices():
    from tagavlm_plugin.agent import TagaVLMAgentConfig
    from tagavlm_plugin.config_utils import ConfigError
    from tagavlm_plugin.star_attention import resolve_star_attention

    assert resolve_star_attention("auto", "cpu") == STAR_SDPA == resolve_star_attention("auto", "cuda", training=True)
    assert resolve_star_attention(STAR_FLEX, "cpu") == STAR_FLEX
    with pytest.raises(ValueError, match="not one of"):
        resolve_star_attention("flash", "cpu")
    assert TagaVLMAgentConfig().attention == "auto"
    with pytest.raises(ConfigError, match="attention: 'flash'"):
        TagaVLMAgentConfig(attention="flash")
