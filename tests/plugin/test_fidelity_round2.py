"""Issue 29: the switches the first fidelity round left open — the generation limit (``max_new_tokens``:
16 or the authors' 4,096) and float16 pixels (``fidelity.pixel_dtype``) — each tested both ways, and
FloydGraph against true shortest paths on every R2R val_unseen map state (``../shared/data``)."""
from __future__ import annotations

import pytest
import torch

from tagavlm_plugin.agent import AUTHORS_MAX_NEW_TOKENS, PROFILES, TagaVLMAgentConfig
from tagavlm_plugin.config_utils import from_dict
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import TINY_SPECIAL_TOKENS, tiny_config
from tests.plugin.test_fidelity import WALK, model, observation, walked_agent  # noqa: F401 (fixture)

# --- max_new_tokens: 16 (ours) / 4,096 until end-of-turn (authors) -------------------------------


def test_generation_limit_follows_the_profile_and_an_explicit_value_wins():
    assert PROFILES["ours"]["max_new_tokens"] == 16
    assert PROFILES["authors"]["max_new_tokens"] == AUTHORS_MAX_NEW_TOKENS == 4096
    assert TagaVLMAgentConfig().max_new_tokens == 16
    authors = from_dict(TagaVLMAgentConfig, {"compat": "authors"})
    assert authors.max_new_tokens == 4096 and authors.fidelity_report()["max_new_tokens"] == 4096
    assert from_dict(TagaVLMAgentConfig, {"compat": "authors", "max_new_tokens": 16}).max_new_tokens == 16


RAMBLE = "node 4" + " ." * 12 + " stop"
"""6 + 24 + 5 = 35 byte-level tokens: "node 4" within the first 16, "stop" only after them."""


def scripted_model(script: list[int]) -> TagaVLMForConditionalGeneration:
    """A tiny model whose greedy output is ``script`` then ``<|im_end|>``, whatever it sees: the k-th
    LM-head call of a generation (the prefill, then one per token) favours token k by 1e4."""
    torch.manual_seed(2)
    scripted = TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval()
    calls = [0]
    tokens = script + [TINY_SPECIAL_TOKENS["<|im_end|>"]]

    def favour_next(module, args, output):
        output = output.clone()
        output[..., tokens[min(calls[0], len(tokens) - 1)]] += 1e4
        calls[0] += 1
        return output

    scripted.lm_head.register_forward_hook(favour_next)
    scripted.calls = calls
    return scripted


@pytest.mark.parametrize("limit", [16, None])
def test_generation_limit_switch_changes_the_parsed_answer(limit):
    """Authors' parsing of a model that says "stop" only after token 16: 16 tokens read "node 4" (a
    move to X), the authors' limit reads the whole text up to ``<|im_end|>``, where "stop" wins."""
    probe = walked_agent(scripted_model([]), "authors")
    script = probe.processor.encode_text(RAMBLE)
    assert len(script) > 16 and "stop" not in probe.tokenizer.decode(script[:16])
    scripted = scripted_model(script)
    options = {} if limit is None else {"max_new_tokens": limit}
    agent = walked_agent(scripted, "authors", **options)
    assert agent.config.max_new_tokens == (limit or 4096)
    generated = []
    real_generate = agent.model.generate

    def spy(**kwargs):
        scripted.calls[0] = 0
        out = real_generate(**kwargs)
        generated.append(out[0, kwargs["input_ids"].shape[1]:].tolist())
        return out

    agent.model.generate = spy
    action = agent.act_batch([observation(*WALK[-1])])[0]
    end = TINY_SPECIAL_TOKENS["<|im_end|>"]
    if limit == 16:
        assert generated == [script[:16]] and action.target == "X"
    else:
        assert generated == [script + [end]] and action.target is None  # stops at end-of-turn


# --- fidelity.pixel_dtype: float16 (authors) / model ------------------------------------------------


@pytest.mark.parametrize("pixel_dtype", ["float16", "model"])
def test_pixel_dtype_switch(model, pixel_dtype):  # noqa: F811 (the fixture)
    """float32 model: under ``float16`` the vision tower gets the processor's pixels rounded to fp16
    (exactly, and not all of them are fp16 numbers); under ``model`` the processor's pixels unchanged."""
    agent = walked_agent(model, "ours", fidelity={"pixel_dtype": pixel_dtype})
    assert agent.fidelity.pixel_dtype == pixel_dtype and model.dtype == torch.float32
    processed, fed = [], []
    real_processor, real_encode = agent.processor.image_processor, agent.model.encode_images

    def processor_spy(images):
        out = real_processor(images)
        processed.append(out.clone())
        return out

    def encode_spy(pixel_values, pool=True):
        fed.append(pixel_values.clone())
        return real_encode(pixel_values, pool=pool)

    agent.processor.image_processor = processor_spy
    agent.model.encode_images = encode_spy
    agent.act_batch([observation(*WALK[-1])])
    assert len(processed) == len(fed) >= 1
    pixels, seen = torch.cat(processed), torch.cat(fed)
    assert pixels.dtype == seen.dtype == torch.float32
    rounded = pixels.to(torch.float16).to(torch.float32)
    assert not torch.equal(rounded, pixels)  # the rounding is visible on these images
    assert torch.equal(seen, rounded if pixel_dtype == "float16" else pixels)


# --- FloydGraph = true shortest paths on R2R (docs/FIDELITY.md row 5) -------------------------------


def test_floyd_graph_equals_shortest_paths_on_r2r_val_unseen(data_dir):
    """Every map state of the ground-truth walks of the whole split, and of the random baseline's
    walks on the first 300 episodes (``benchmarks/floyd_r2r.py`` runs all of them for the doc)."""
    from benchmarks.floyd_r2r import RANDOM_MOVES, compare
    from harness_adapters.builtin.episodes import load_episodes_file, split_file

    episodes = load_episodes_file(split_file(data_dir, "val_unseen"))
    truth = compare(str(data_dir), "val_unseen", "ground_truth")
    assert truth.episodes == len(episodes) and truth.states == sum(len(ep["path"]) for ep in episodes)
    assert truth.states_differing == 0 and truth.max_abs_difference_m < 1e-9
    walked = compare(str(data_dir), "val_unseen", "random", max_episodes=300)
    assert walked.episodes == 300 and 300 < walked.states <= 300 * (RANDOM_MOVES + 1)
    assert walked.states_differing == 0 and walked.max_abs_difference_m < 1e-9
