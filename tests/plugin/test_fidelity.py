"""Issue 16 §2-3: the ``authors`` compatibility profile, one test per switch (each fails flipped),
and the end-to-end check of a 3-step walk with one backtrack against values computed here from
first principles (the authors' template, byte-level token ids, pad-to-square + SigLIP
normalisation at 384 px, DUET FloydGraph relaxations, fp16 rounding).

The walk: A sees B and C (in that order); the agent goes to C (sees A, X), then back through A to B
(sees A, X). Visit order A, C, B; first-observation order A, B, C. Under ``authors`` the current
slot therefore shows C while the agent stands on B.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np
import pytest
import torch
from PIL import Image

from tagavlm_plugin.agent import PROFILES, FidelityOptions, TagaVLMAgent, TagaVLMAgentConfig
from tagavlm_plugin.agent_api import Episode
from tagavlm_plugin.config_utils import ConfigError, from_dict
from tagavlm_plugin.image_stores import ImageStore
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import TINY_IMAGE_TOKEN_ID, TINY_SPECIAL_TOKENS, tiny_config, tiny_tokenizer
from tagavlm_plugin.prompt import AUTHORS_SYSTEM_PROMPT, build_prompt, parse_answer, parse_answer_authors
from tagavlm_plugin.star_attention import (
    STAR_EAGER,
    STAR_SDPA,
    star_eager_attention_forward,
    star_sdpa_attention_forward,
)
from tagavlm_plugin.topo_map import FLOYD_UNREACHABLE_M, CandidateObs, TopoMap

AUTHORS_SYSTEM_SHA256 = "0c8c95ca999ef8cff3dcd8b5a90bb3d061c54c03981dda4242bbe35b652c5df7"
"""sha256 of ``conv_qwen_nav.system`` in their ``llava/conversation.py`` (it starts with the header)."""
AUTHORS_SYSTEM_HEADER = "<|im_start|>system\n"
SCAN = "scan"
INSTRUCTION = "Walk past  the sofa\nand stop."
"""Double space and newline: the authors feed the instruction as the dataset gives it."""
POSITIONS = {"A": (0.0, 0.0, 0.0), "B": (3.1, 0.2, 0.1), "C": (-0.3, 4.2, 0.05), "X": (2.9, 4.4, 0.3)}
VIEW_INDEX = {("A", "B"): 13, ("A", "C"): 16, ("C", "A"): 20, ("C", "X"): 14, ("B", "A"): 22, ("B", "X"): 17}
WALK = [("A", ["B", "C"]), ("C", ["A", "X"]), ("B", ["A", "X"])]
PANORAMA_SIZE = (64, 32)
"""2:1 panoramas: padded to square above and below."""
VIEW_SIZE = (32, 24)
SIGLIP_SIZE = 384
SIGLIP_PATCH = 14
PAD_LEVEL = 127
"""LLaVA's expand2square fill: int(0.5 * 255)."""


def log_gap(a: dict[str, float], b: dict[str, float]) -> float:
    """Largest |log p - log q| over the answers (the tiny model's answer probabilities are peaked)."""
    assert set(a) == set(b)
    return max(abs(math.log(max(a[k], 1e-300)) - math.log(max(b[k], 1e-300))) for k in a)


def colour(key: tuple) -> tuple[int, int, int]:
    digest = hashlib.md5(repr(key).encode()).digest()
    return digest[0], digest[1], digest[2]


class UniformStore(ImageStore):
    """Every panorama and view is one uniform colour, so resized pixels are known exactly."""

    def panorama(self, scan, viewpoint):
        return Image.new("RGB", PANORAMA_SIZE, colour(("pano", viewpoint)))

    def view(self, scan, viewpoint, view_index):
        return Image.new("RGB", VIEW_SIZE, colour(("view", viewpoint, view_index)))


def observation(vp: str, seen: list[str]) -> dict:
    cands = [{"viewpointId": c, "position": POSITIONS[c], "pointId": VIEW_INDEX[(vp, c)]} for c in seen]
    return {"instr_id": "e", "viewpoint": vp, "position": POSITIONS[vp], "candidate": cands}


def walk_map(steps=WALK) -> TopoMap:
    topo = TopoMap()
    for vp, seen in steps:
        topo.update(vp, POSITIONS[vp], [CandidateObs(c, POSITIONS[c], VIEW_INDEX[(vp, c)]) for c in seen])
    return topo


def metres(a: str, b: str) -> float:
    return math.dist(POSITIONS[a], POSITIONS[b])


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = TagaVLMForConditionalGeneration(tiny_config(star_init="normal", star_std=0.5)).eval()
    with torch.no_grad():
        for layer in m.language_model.layers:
            layer.self_attn.star_proj.bias.normal_(0.0, 2.0)  # b_h matters only at decode time
    return m


def make_agent(model, compat="authors", tokenizer=None, store=None, **options) -> TagaVLMAgent:
    config = from_dict(TagaVLMAgentConfig, {"compat": compat, **options})
    return TagaVLMAgent(config, model, tokenizer or tiny_tokenizer(), store or UniformStore())


def walked_agent(model, compat="authors", **options) -> TagaVLMAgent:
    agent = make_agent(model, compat, **options)
    agent.reset_batch([Episode("e", SCAN, "A", 0.0, INSTRUCTION)])
    for vp, seen in WALK:
        agent._observe(agent._states[0], observation(vp, seen))
    return agent


def prompt_of(agent: TagaVLMAgent):
    st = agent._states[0]
    return build_prompt(st.episode.instruction, st.topo_map, agent._prompt_config)


# --- the profile --------------------------------------------------------------------------------


def test_profiles_name_every_switch_and_resolve():
    names = {f.name for f in dataclasses.fields(FidelityOptions)} | {"decode", "budget_fallback", "max_new_tokens"}
    assert set(PROFILES["ours"]) == set(PROFILES["authors"]) == names
    ours = TagaVLMAgentConfig()
    assert ours.compat == "ours" and ours.decode == "constrained" and ours.budget_fallback == "best_scored"
    authors = from_dict(TagaVLMAgentConfig, {"compat": "authors"})
    # grounding: our REVERIE step under either profile (the authors' release has none)
    assert authors.fidelity_report() == {"compat": "authors", **PROFILES["authors"], "grounding": "ours"}
    assert ours.fidelity_report() == {"compat": "ours", **PROFILES["ours"], "grounding": "ours"}
    mixed = from_dict(TagaVLMAgentConfig, {"compat": "authors", "decode": "constrained",
                                           "fidelity": {"node_order": "visit"}})
    assert mixed.decode == "constrained" and mixed.fidelity.node_order == "visit"
    assert mixed.fidelity.distances == "floyd" and mixed.budget_fallback == "authors"


@pytest.mark.parametrize(("options", "field"), [
    ({"compat": "theirs"}, "compat"),
    ({"fidelity": {"node_order": "random"}}, "fidelity.node_order"),
    ({"fidelity": {"colour": 1}}, "fidelity.colour"),
    ({"prompt": {"node_order": "first_observation"}}, "prompt.node_order"),
])
def test_bad_profile_options_name_the_field(options, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        from_dict(TagaVLMAgentConfig, options, "agent_options")


def test_released_checkpoint_eval_configs_default_to_authors():
    from pathlib import Path

    from tagavlm_plugin.agent import load_agent_config

    root = Path(__file__).resolve().parents[2] / "eval_configs"
    configs = {path: load_agent_config(path) for path in sorted(root.glob("r2r_*tagavlm*.yaml"))}
    released = [path for path, config in configs.items() if config.checkpoint.parts[0] == "checkpoints"]
    assert len(released) == 4  # 0.5B and 7B on val_seen and val_unseen
    for path, config in configs.items():
        # The ablations evaluate checkpoints trained here (our prompt): they keep our profile.
        assert config.compat == ("authors" if path in released else "ours"), path.name


# --- prompt_text ---------------------------------------------------------------------------------


def test_authors_system_prompt_is_conv_qwen_nav_byte_for_byte():
    assert hashlib.sha256((AUTHORS_SYSTEM_HEADER + AUTHORS_SYSTEM_PROMPT).encode()).hexdigest() == AUTHORS_SYSTEM_SHA256


@pytest.mark.parametrize("compat", ["authors", "ours"])
def test_prompt_text_switch(model, compat):
    prompt = prompt_of(walked_agent(model, "ours", fidelity={"prompt_text": compat}))
    if compat == "authors":
        assert prompt.system == AUTHORS_SYSTEM_PROMPT and INSTRUCTION in prompt.user
    else:
        assert prompt.system != AUTHORS_SYSTEM_PROMPT and "Walk past the sofa and stop." in prompt.user


# --- node_order ----------------------------------------------------------------------------------


@pytest.mark.parametrize("order", ["first_observation", "visit"])
def test_node_order_switch_after_a_backtrack(model, order):
    prompt = prompt_of(walked_agent(model, "ours", fidelity={"node_order": order}))
    kinds = [(n.viewpoint, n.kind) for n in prompt.nodes]
    if order == "first_observation":
        assert kinds == [("A", "visited"), ("B", "visited"), ("C", "current"), ("X", "candidate")]
        # <node>2</node> is the node stood on: stop; the "current" slot 3 is a move to C.
        assert prompt.valid_targets == {0: None, 1: "A", 3: "C", 4: "X"}
        assert prompt.nodes[3].image.views == (("B", VIEW_INDEX[("B", "X")]), ("C", VIEW_INDEX[("C", "X")]))
    else:
        assert kinds == [("A", "visited"), ("C", "visited"), ("B", "current"), ("X", "candidate")]
        assert prompt.valid_targets == {0: None, 1: "A", 2: "C", 4: "X"}
        assert prompt.nodes[3].image.views == (("C", VIEW_INDEX[("C", "X")]), ("B", VIEW_INDEX[("B", "X")]))


# --- distances -----------------------------------------------------------------------------------


ONE_WAY_POSITIONS = {"P": (0.0, 0.0, 0.0), "Q": (3.0, 0.0, 0.0), "R": (3.0, 3.0, 0.0), "S": (-2.0, 0.0, 0.0)}


def one_way_map() -> TopoMap:
    """P sees Q and S; Q sees R; R sees Q and P (P never saw R: one-way visibility)."""
    topo = TopoMap()
    pos = ONE_WAY_POSITIONS
    topo.update("P", pos["P"], [CandidateObs("Q", pos["Q"], 1), CandidateObs("S", pos["S"], 2)])
    topo.update("Q", pos["Q"], [CandidateObs("R", pos["R"], 3)])
    topo.update("R", pos["R"], [CandidateObs("Q", pos["Q"], 4), CandidateObs("P", pos["P"], 5)])
    return topo


def test_floyd_graph_overestimates_where_duet_does():
    """S-R: FloydGraph keeps S-P-Q-R = 2 + 3 + 3 (the new edge R-P would need a step through P
    again); the true path S-P-R is 2 + sqrt(18)."""
    topo = one_way_map()
    order = ["P", "Q", "R", "S"]
    floyd, exact = topo.floyd_distance_matrix(order), topo.distance_matrix(order)
    assert floyd[3, 2] == pytest.approx(8.0) and exact[3, 2] == pytest.approx(2 + math.sqrt(18))
    assert floyd[0, 2] == pytest.approx(math.sqrt(18))  # through R itself: relaxed
    fresh = TopoMap()
    fresh.update("P", (0, 0, 0), [])
    assert fresh.floyd_distance_matrix(["P"]).tolist() == [[0.0]]
    assert FLOYD_UNREACHABLE_M > 1e7


@pytest.mark.parametrize("source", ["floyd", "shortest"])
def test_distance_source_switch(model, source):
    agent = make_agent(model, "ours", fidelity={"distances": source, "fp16_distances": False})
    agent.reset_batch([Episode("e", SCAN, "P", 0.0, "go")])
    st = agent._states[0]
    st.topo_map = one_way_map()
    prompt = build_prompt("go", st.topo_map, agent._prompt_config)
    distances = agent._node_distances(st, prompt)
    s, r = prompt.index_of("S") - 1, prompt.index_of("R") - 1
    expected = 8.0 if source == "floyd" else 2 + math.sqrt(18)
    assert float(distances[s, r]) == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("fp16", [True, False])
def test_fp16_distance_switch(model, fp16):
    agent = walked_agent(model, "ours", fidelity={"fp16_distances": fp16})
    prompt = prompt_of(agent)
    distances = agent._node_distances(agent._states[0], prompt).numpy()
    exact = prompt.node_distances.astype(np.float32)
    rounded = exact.astype(np.float16).astype(np.float32)
    assert not np.array_equal(exact, rounded)  # the case is sensitive
    np.testing.assert_array_equal(distances, rounded if fp16 else exact)


# --- vocabulary ----------------------------------------------------------------------------------


def _truncated_copy(model, size: int) -> TagaVLMForConditionalGeneration:
    """What the authors' loader builds: embeddings and LM head cut to the tokenizer's length."""
    config = tiny_config(star_init="normal", text={"vocab_size": size})
    small = TagaVLMForConditionalGeneration(config).eval()
    state = {k: (v[:size] if k in ("lm_head.weight", "model.language_model.embed_tokens.weight") else v)
             for k, v in model.state_dict().items()}
    small.load_state_dict(state)
    return small


@pytest.mark.parametrize("vocabulary", ["tokenizer", "checkpoint"])
def test_vocabulary_switch_equals_a_truncated_head(vocabulary):
    torch.manual_seed(3)
    big = TagaVLMForConditionalGeneration(tiny_config(star_init="normal", text={"vocab_size": 400})).eval()
    tokenizer = tiny_tokenizer()
    assert len(tokenizer) == 320 < 400
    small = _truncated_copy(big, len(tokenizer))

    def scores(m, vocab):
        agent = make_agent(m, "ours", tokenizer=tokenizer, fidelity={"vocabulary": vocab})
        agent.reset_batch([Episode("e", SCAN, "A", 0.0, "go")])
        return agent.act_batch([observation(*WALK[0])])[0].scores

    gap = log_gap(scores(big, vocabulary), scores(small, "checkpoint"))
    assert (gap < 1e-4) == (vocabulary == "tokenizer"), gap


# --- single-image prompts ------------------------------------------------------------------------


@pytest.mark.parametrize("pool", [False, True])
def test_single_image_prompt_pooling_switch(model, pool):
    agent = make_agent(model, "ours", fidelity={"pool_single_image": pool})
    agent.reset_batch([Episode("e", SCAN, "A", 0.0, "go")])
    st = agent._observe(agent._states[0], {"viewpoint": "A", "position": POSITIONS["A"], "candidate": []})
    prompt = build_prompt("go", st.topo_map, agent._prompt_config)
    assert len(prompt.nodes) == 1
    inputs = agent._model_inputs([st], [prompt], agent._pooled(prompt))
    config = model.config
    grid = (config.vision_config.image_size - config.vision_config.patch_size) // config.vision_config.patch_size + 1
    unpooled = grid * grid + 1  # 27 * 27 + 1 = 730 for the released model
    assert inputs["image_features"].shape[1] == (config.tokens_per_image if pool else unpooled)
    action = agent.act_batch([{"viewpoint": "A", "position": POSITIONS["A"], "candidate": []}])[0]
    assert action.stop  # the only action with no candidates; the model ran on these features


# --- decode-time STAR bias ------------------------------------------------------------------------


@pytest.mark.parametrize("attention", [star_sdpa_attention_forward, star_eager_attention_forward],
                         ids=[STAR_SDPA, STAR_EAGER])
def test_decode_bias_from_the_definition(attention):
    """Generated queries (positions >= P) get b_h on the P prompt keys: softmax(qk/sqrt(d) + b) v."""
    torch.manual_seed(0)
    heads, dim, prompt_length, generated = 2, 8, 5, 3
    module = torch.nn.Module()
    module.star_proj = torch.nn.Linear(1, heads)
    with torch.no_grad():
        module.star_proj.bias.copy_(torch.tensor([1.5, -2.0]))
    module.is_causal = True
    query = torch.randn(1, heads, generated, dim)
    key = torch.randn(1, heads, prompt_length + generated, dim)
    value = torch.randn(1, heads, prompt_length + generated, dim)
    causal = torch.ones(generated, prompt_length + generated, dtype=torch.bool).tril(prompt_length)
    mask = causal[None, None]
    out, _ = attention(module, query, key, value, mask, scaling=dim**-0.5, star_prompt_length=prompt_length)
    scores = query @ key.transpose(-1, -2) * dim**-0.5
    scores[..., :prompt_length] += module.star_proj.bias.detach()[None, :, None, None]
    scores = scores.masked_fill(~mask, float("-inf"))
    expected = (scores.softmax(-1) @ value).transpose(1, 2)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    plain, _ = attention(module, query, key, value, mask, scaling=dim**-0.5)
    assert (plain - expected).abs().max() > 1e-3  # without it: different (the switch matters)


@pytest.mark.parametrize("bias", [True, False])
def test_decode_star_bias_switch_in_constrained_scoring(model, bias):
    """Continuation tokens of multi-token answers are generated text: the bias changes their scores."""
    def scores(flag):
        agent = walked_agent(model, "ours", fidelity={"decode_star_bias": flag})
        st = agent._states[0]
        prompt = build_prompt(st.episode.instruction, st.topo_map, agent._prompt_config)
        with torch.inference_mode():
            return agent._score_answers(agent._model_inputs([st], [prompt]), [prompt])[0]

    gap = log_gap(scores(bias), scores(False))
    assert (gap > 1e-3) == bias, gap


def test_decode_star_bias_reaches_generate(model):
    """generate() with the bias: its step-2 logits equal a manual cached step with the bias."""
    agent = walked_agent(model, "ours", decode="generate", budget_fallback="authors",
                         fidelity={"decode_star_bias": True})
    st = agent._states[0]
    prompt = build_prompt(st.episode.instruction, st.topo_map, agent._prompt_config)
    inputs = agent._model_inputs([st], [prompt])
    with torch.inference_mode():
        out = model.generate(**inputs, max_new_tokens=2, min_new_tokens=2, do_sample=False, output_logits=True,
                             return_dict_in_generate=True, eos_token_id=agent._end_id, pad_token_id=0)
        first = model(**inputs, use_cache=True)
        token = out.sequences[:, -2:-1]
        assert int(token) == int(first.logits[0, -1].argmax())
        mask = torch.cat([first.attention_mask, torch.ones_like(token)], dim=1)
        step = {"input_ids": token, "attention_mask": mask, "cache": first.cache}
        with_bias = model(**step, star_prompt_length=inputs["star_prompt_length"]).logits[0, -1]
    assert inputs["star_prompt_length"] == first.attention_mask.shape[1]
    torch.testing.assert_close(out.logits[1][0], with_bias, atol=1e-4, rtol=1e-4)
    with torch.inference_mode():
        first = model(**inputs, use_cache=True)
        without = model(input_ids=token, attention_mask=mask, cache=first.cache).logits[0, -1]
    assert (without - with_bias).abs().max() > 1e-3


# --- answer parsing ------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "authors", "ours"), [
    ("<node>4</node> or <stop>", 0, 4),
    ("node 6", 6, None),
    ("<node>3</node><|im_end|>", 3, 3),
    ("<node>123</node>", 0, 123),
    ("<node>9</node>", 0, 9),  # outside the 6 nodes
    ("go to 2", 0, None),  # no "node"
    ("<STOP>", 0, 0),
])
def test_answer_parsing_rules(text, authors, ours):
    assert parse_answer_authors(text, num_nodes=6) == authors
    assert parse_answer(text) == ours


@pytest.mark.parametrize("parsing", ["authors", "ours"])
def test_answer_parsing_switch_in_generate(model, parsing, monkeypatch):
    agent = walked_agent(model, "ours", decode="generate", budget_fallback="authors",
                         fidelity={"answer_parsing": parsing})
    text_ids = agent.processor.encode_text("node 4")

    def fake_generate(input_ids, **kwargs):
        return torch.cat([input_ids, torch.tensor([text_ids])], dim=1)

    monkeypatch.setattr(agent.model, "generate", fake_generate)
    action = agent.act_batch([observation(*WALK[-1])])[0]
    assert action.target == ("X" if parsing == "authors" else None)


def test_budget_fallback_follows_the_profile():
    assert from_dict(TagaVLMAgentConfig, {"compat": "authors"}).budget_fallback == "authors"
    assert from_dict(TagaVLMAgentConfig, {"compat": "ours"}).budget_fallback == "best_scored"


# --- issue 20 §3: no special token in free generation ---------------------------------------------


def test_generate_never_emits_the_image_placeholder(model):
    """A model biased to emit <image>: fed back, it would be read as a placeholder (ValueError)."""
    torch.manual_seed(1)
    biased = TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval()
    im_start = TINY_SPECIAL_TOKENS["<|im_start|>"]

    def favour_specials(module, args, output):
        output = output.clone()
        output[..., TINY_IMAGE_TOKEN_ID] += 1e4
        output[..., im_start] += 5e3
        return output

    biased.lm_head.register_forward_hook(favour_specials)
    agent = make_agent(biased, "ours", decode="generate", budget_fallback="authors", max_new_tokens=4)
    assert TINY_IMAGE_TOKEN_ID in agent._suppressed and im_start in agent._suppressed
    assert TINY_SPECIAL_TOKENS["<|im_end|>"] not in agent._suppressed
    agent.reset_batch([Episode("e", SCAN, "A", 0.0, "go")])
    seen = []
    real_generate = agent.model.generate

    def spy(**kwargs):
        out = real_generate(**kwargs)
        seen.append(out[:, kwargs["input_ids"].shape[1]:])
        return out

    agent.model.generate = spy
    agent.act_batch([observation(*WALK[0])])
    assert seen and not bool(torch.isin(seen[0], torch.tensor(agent._suppressed)).any())


# --- end to end: the authors' pipeline on a 3-step walk with one backtrack ------------------------


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2's byte -> printable symbol table (the byte-level alphabet of the tiny tokenizer)."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    symbols = printable[:]
    extra = 0
    for b in range(256):
        if b not in printable:
            printable.append(b)
            symbols.append(256 + extra)
            extra += 1
    return {b: chr(s) for b, s in zip(printable, symbols)}


def expected_ids(text: str) -> list[int]:
    """Token ids of the tiny byte-level tokenizer: specials by id, ``<image>`` -> its id, else bytes."""
    alphabet = sorted(_bytes_to_unicode().values())
    byte_id = {b: alphabet.index(sym) for b, sym in _bytes_to_unicode().items()}
    specials = {**TINY_SPECIAL_TOKENS, "<image>": TINY_IMAGE_TOKEN_ID}
    ids, i = [], 0
    while i < len(text):
        for token, token_id in specials.items():
            if text.startswith(token, i):
                ids.append(token_id)
                i += len(token)
                break
        else:
            ids.extend(byte_id[b] for b in text[i].encode("utf-8"))
            i += 1
    return ids


def siglip_value(level: int) -> float:
    return (level / 255.0 - 0.5) / 0.5


@pytest.fixture(scope="module")
def released_layout_model(tmp_path_factory):
    """A checkpoint in the authors' llava_qwen layout with a 27 x 27 grid of 14 px patches."""
    from tagavlm_plugin.checkpoints import load_tagavlm
    from tests.plugin.test_checkpoints import TINY_VISION_HEADS, write_llava_qwen

    torch.manual_seed(0)
    writer = TagaVLMForConditionalGeneration(
        tiny_config(star_init="normal", vision={"image_size": SIGLIP_SIZE, "patch_size": SIGLIP_PATCH})
    ).eval()
    folder = write_llava_qwen(writer, tmp_path_factory.mktemp("release") / "tagavlm")
    model, tokenizer = load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)
    return model, tokenizer


def test_end_to_end_authors_walk_with_a_backtrack(released_layout_model):
    model, tokenizer = released_layout_model
    agent = TagaVLMAgent(from_dict(TagaVLMAgentConfig, {"compat": "authors"}), model, tokenizer, UniformStore())
    captured = []
    real_encode = agent.model.encode_images

    def capture(pixels, **kwargs):
        captured.append(pixels.clone())
        return real_encode(pixels, **kwargs)

    agent.model.encode_images = capture
    agent.reset_batch([Episode("e", SCAN, "A", 0.0, INSTRUCTION)])
    for vp, seen in WALK:
        st = agent._observe(agent._states[0], observation(vp, seen))
    prompt = build_prompt(INSTRUCTION, st.topo_map, agent._prompt_config)
    inputs = agent._model_inputs([st], [prompt])

    # Prompt: their conv_qwen_nav + CHATML separators around their question; traj = A, B, C
    # (first observation), traj[-1] = C in the current slot, X the candidate (index 4).
    node = "<node><idx>{}</idx><image></node>"
    question = (f"<nav>{INSTRUCTION}</nav>historical observation:{{{node.format(1)}{node.format(2)}}};"
                f"current observation:{{{node.format(3)}}};candidate observation:{{{node.format(4)}}}")
    full_system = AUTHORS_SYSTEM_HEADER + AUTHORS_SYSTEM_PROMPT
    assert hashlib.sha256(full_system.encode()).hexdigest() == AUTHORS_SYSTEM_SHA256
    text = full_system + "<|im_end|>" + "\n" + "<|im_start|>user" + "\n" + question + "<|im_end|>" + "\n"
    text += "<|im_start|>assistant" + "\n"
    assert prompt.text == text
    assert inputs["input_ids"][0].tolist() == expected_ids(text)
    assert prompt.valid_targets == {0: None, 1: "A", 3: "C", 4: "X"}  # 2 = B, stood on: stop

    # Pixels: A, B, C panoramas then X's views from B then C (observation order), each padded to a
    # square with 127, resized to 384, scaled and normalised with mean = std = 0.5, then rounded to
    # float16 as their processor casts them (pixel_dtype: float16; the model runs in float32 here).
    pixels = torch.cat(captured)

    def siglip_pixels(levels) -> torch.Tensor:
        return torch.tensor([siglip_value(c) for c in levels]).to(torch.float16).to(torch.float32)

    assert pixels.shape == (4, 3, SIGLIP_SIZE, SIGLIP_SIZE)
    centre, band = SIGLIP_SIZE // 2, SIGLIP_SIZE // 8
    for k, vp in enumerate(["A", "B", "C"]):
        level = colour(("pano", vp))
        torch.testing.assert_close(pixels[k, :, centre, centre], siglip_pixels(level))
        torch.testing.assert_close(pixels[k, :, band // 2, centre], siglip_pixels([PAD_LEVEL] * 3))
    left, right = SIGLIP_SIZE // 4, 3 * SIGLIP_SIZE // 4
    for col, observer in ((left, "B"), (right, "C")):
        level = colour(("view", observer, VIEW_INDEX[(observer, "X")]))
        torch.testing.assert_close(pixels[3, :, centre, col], siglip_pixels(level))

    # Distances: FloydGraph by hand (update(A), then C, then B), float32 then float16.
    ab, ac, cx, bx = metres("A", "B"), metres("A", "C"), metres("C", "X"), metres("B", "X")
    ax = min(ac + cx, ab + bx)
    bc = ab + ac  # through A; X is not visited, so B-X-C is no path
    expected = np.array([[0, ab, ac, ax], [ab, 0, bc, bx], [ac, bc, 0, cx], [ax, bx, cx, 0]])
    expected = expected.astype(np.float32).astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(inputs["node_distances"][0].numpy(), expected)
    assert inputs["star_prompt_length"] == len(expected_ids(text)) + 4 * (model.config.tokens_per_image - 1)
