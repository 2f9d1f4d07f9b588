"""TagaVLMAgent's REVERIE grounding step on the tiny random model: the answer is always a candidate,
the cached batched scores equal an uncached full-forward reference, each object is shown by its
largest sighting's crop scaled to the store, STAR adds no bias, and bad or absent input is handled."""
from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from harness_adapters.demo.pipeline import torch_threads
from tagavlm_plugin.agent import TagaVLMAgent, TagaVLMAgentConfig
from tagavlm_plugin.agent_api import Episode, ObjectView, Observation
from tagavlm_plugin.config_utils import ConfigError, from_dict
from tagavlm_plugin.grounding import BOX_VIEW_SIZE, build_grounding_prompt, crop_object
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config, tiny_tokenizer
from tagavlm_plugin.prompt import IM_END
from tagavlm_plugin.star_attention import STAR_ATTR, star_projections
from tests.plugin.test_agent import RandomImageStore

SCAN = "scanG"
INSTRUCTION = "Go to the kitchen and find the red fridge"


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def tokenizer():
    return tiny_tokenizer()


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval()


def _agent(model, tokenizer, store=None, **options) -> TagaVLMAgent:
    return TagaVLMAgent(from_dict(TagaVLMAgentConfig, options), model, tokenizer, store or RandomImageStore())


def _objects(count: int, seed: int) -> tuple[ObjectView, ...]:
    """``count`` objects with one to three sightings each (distinct areas, so the largest is unique)."""
    rng = np.random.default_rng(seed)
    objects = []
    for k in range(count):
        sightings = []
        for _ in range(int(rng.integers(1, 4))):
            w, h = float(rng.integers(8, 300)), float(rng.integers(8, 200))
            x, y = float(rng.integers(0, 640 - int(w))), float(rng.integers(0, 480 - int(h)))
            sightings.append((int(rng.integers(0, 36)), (x, y, w, h)))
        objects.append(ObjectView(f"{seed}{k:02d}", tuple(sightings)))
    return tuple(objects)


def _episodes(counts: list[int]) -> tuple[list[Episode], list[Observation]]:
    episodes = [Episode(f"ep{r}", SCAN, f"start{r}", 0.0, f"{INSTRUCTION} number {r}") for r in range(len(counts))]
    observations = [Observation(f"stop{r}", instr_id=f"ep{r}", objects=_objects(n, seed=r + 1))
                    for r, n in enumerate(counts)]
    return episodes, observations


def _scores(agent: TagaVLMAgent, counts: list[int]) -> list[dict[str, float] | None]:
    episodes, observations = _episodes(counts)
    agent.reset_batch(episodes)
    return agent.score_objects(observations)


def _reference(model, tokenizer, store, episode: Episode, ob: Observation) -> dict[str, float]:
    """Uncached: one full forward of prompt + answer per candidate, summed answer-token log-probs,
    softmax over the candidates; crops taken from each object's largest box independently."""
    agent = _agent(model, tokenizer, store)  # only for its processor (text -> ids, images -> pixels)
    crops, images = [], []
    for obj in ob.objects:
        view_index, box = max(obj.sightings, key=lambda s: s[1][2] * s[1][3])
        crops.append((obj.obj_id, ob.viewpoint, view_index, box))
        images.append(crop_object(store.view(episode.scan, ob.viewpoint, view_index), box))
    from tagavlm_plugin.grounding import ObjectCrop

    prompt = build_grounding_prompt(episode.instruction, [ObjectCrop(*c) for c in crops])
    prompt_ids = agent.processor.encode_text(prompt.text)
    with torch.no_grad():
        features = model.encode_images(agent.processor.image_processor(images))  # (K, T, H)
        k = len(images)
        logps = []
        for answer in prompt.valid_actions:
            answer_ids = tokenizer.encode(answer + IM_END, add_special_tokens=False)
            ids = torch.tensor([prompt_ids + answer_ids])
            out = model(input_ids=ids, image_features=features, node_distances=torch.zeros(1, k, k))
            logp = out.logits[0, -len(answer_ids) - 1:-1].float().log_softmax(-1)  # (A, V)
            logps.append(float(logp[torch.arange(len(answer_ids)), answer_ids].sum()))
    probs = torch.tensor(logps, dtype=torch.float64).softmax(0)
    return {obj_id: float(p) for obj_id, p in zip(prompt.valid_actions.values(), probs)}


# --- the answer and its scores ------------------------------------------------------------------


def test_the_answer_is_always_one_of_the_candidates(model, tokenizer):
    counts = [1, 2, 3, 5, 8, 13]
    bf16 = copy.deepcopy(model)  # the agent casts its model in place
    for weights, options in ((model, {}), (model, {"decode": "generate", "budget_fallback": "authors"}),
                             (model, {"compat": "authors"}), (bf16, {"dtype": "bfloat16"})):
        agent = _agent(weights, tokenizer, **options)
        episodes, observations = _episodes(counts)
        agent.reset_batch(episodes)
        answers = agent.ground_batch(observations)
        scores = agent.score_objects(observations)
        for ob, answer, s in zip(observations, answers, scores):
            ids = [o.obj_id for o in ob.objects]
            assert answer in ids and list(s) == ids
            assert sum(s.values()) == pytest.approx(1.0, abs=1e-9) and all(p > 0 for p in s.values())
            assert answer == max(s, key=s.get)
        assert agent.stats.groundings == 2 * len(counts) and agent.stats.decisions == 0


def test_cached_batched_scores_equal_an_uncached_reference(model, tokenizer):
    store = RandomImageStore()
    counts = [3, 1, 5]
    agent = _agent(model, tokenizer, store, batch_size=4, continuation_batch_size=2, vision_batch_size=4)
    episodes, observations = _episodes(counts)
    agent.reset_batch(episodes)
    got = agent.score_objects(observations)
    for episode, ob, scores in zip(episodes, observations, got):
        expected = _reference(model, tokenizer, store, episode, ob)
        assert list(scores) == list(expected)
        assert max(abs(scores[k] - expected[k]) for k in expected) < 1e-5, (scores, expected)
    assert len({round(p, 6) for p in got[2].values()}) > 1, "a random model should not score objects alike"


@pytest.mark.parametrize("options", [{}, {"compat": "authors"}])
def test_a_batch_equals_one_observation_at_a_time(model, tokenizer, options):
    """Different object counts in one left-padded batch (and, under the authors' profile, a single-crop
    prompt fed unpooled beside pooled ones) score as each observation alone; ``indices`` map them."""
    counts = [4, 1, 7, 2, 1]
    batched = _agent(model, tokenizer, batch_size=4, **options)
    episodes, observations = _episodes(counts)
    batched.reset_batch(episodes)
    order = [3, 0, 4, 1, 2]
    together = batched.score_objects([observations[i] for i in order], order)
    alone = _agent(model, tokenizer, batch_size=1, **options)
    alone.reset_batch(episodes)
    for position, i in enumerate(order):
        (single,) = alone.score_objects([observations[i]], [i])
        assert list(single) == list(together[position])
        assert max(abs(single[k] - together[position][k]) for k in single) < 1e-5


def test_star_adds_no_bias_to_the_grounding_prompt(model, tokenizer):
    """The crops are no map nodes: the scores equal those of the same weights with STAR zeroed, on the
    fast and the reference attention kernel, for one crop and for several."""
    counts = [1, 4, 6]
    star = _scores(_agent(model, tokenizer), counts)
    zeroed = copy.deepcopy(model)
    with torch.no_grad():
        for projection in star_projections(zeroed.model.language_model):
            projection.weight.zero_()
    eager = TagaVLMForConditionalGeneration(tiny_config(star_init="normal", star_attn_implementation="star_eager"))
    eager.load_state_dict(model.state_dict())
    assert any(bool(getattr(layer.self_attn, STAR_ATTR).weight.any()) for layer in model.model.language_model.layers)
    for other in (zeroed, eager.eval()):
        scores = _scores(_agent(other, tokenizer), counts)
        for a, b in zip(star, scores):
            assert list(a) == list(b) and max(abs(a[k] - b[k]) for k in a) < 1e-5


# --- what the model is shown -------------------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_world(tmp_path_factory):
    from harness_adapters.synthetic.world import WorldConfig, generate_world

    return generate_world(tmp_path_factory.mktemp("world"),
                          WorldConfig(seen_houses=1, unseen_houses=1, train_paths_per_house=1, val_paths_per_house=1))


def _scaled_crop(view: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    """The pixels of a 640 x 480 box in a view of another size (edges rounded outward), by hand."""
    height, width = view.shape[:2]
    sx, sy = width / BOX_VIEW_SIZE[0], height / BOX_VIEW_SIZE[1]
    x, y, w, h = box
    return view[math.floor(y * sy):math.ceil((y + h) * sy), math.floor(x * sx):math.ceil((x + w) * sx)]


def test_each_object_is_shown_by_its_largest_sighting_scaled_to_the_store(model, tokenizer, synthetic_world,
                                                                           monkeypatch):
    from harness_adapters.camera_poses import open_image_store

    store = open_image_store(synthetic_world.image_store_config())
    scan = synthetic_world.scans["val_unseen"][0]
    entries = json.loads((synthetic_world.connectivity_dir / f"{scan}_connectivity.json").read_text())
    viewpoint = next(e["image_id"] for e in entries if e["included"])
    objects = (
        ObjectView("7", ((3, (0.0, 0.0, 64.0, 48.0)), (14, (320.0, 240.0, 160.0, 120.0)), (20, (5, 5, 10, 10)))),
        ObjectView("2", ((25, (100.5, 33.3, 250.0, 301.7)),)),
        ObjectView("9", ((0, (0, 0, 100, 100)), (13, (500, 380, 100, 100)))),  # a tie: the first sighting
    )
    largest = {"7": (14, (320.0, 240.0, 160.0, 120.0)), "2": (25, (100.5, 33.3, 250.0, 301.7)),
               "9": (0, (0, 0, 100, 100))}
    agent = _agent(model, tokenizer, store)
    shown: list = []
    real = agent.processor.image_processor
    monkeypatch.setattr(agent.processor, "image_processor", lambda images: shown.extend(images) or real(images))
    agent.reset_batch([Episode("ep0", scan, viewpoint, 0.0, INSTRUCTION)])
    (answer,) = agent.ground_batch([Observation(viewpoint, objects=objects)])
    assert answer in largest and len(shown) == len(objects) == agent.stats.grounding_images
    for obj, image in zip(objects, shown):
        view_index, box = largest[obj.obj_id]
        view = np.asarray(store.view(scan, viewpoint, view_index))
        assert view.shape[:2] != (BOX_VIEW_SIZE[1], BOX_VIEW_SIZE[0])  # the store is smaller: boxes are scaled
        expected = _scaled_crop(view, box)
        assert np.array_equal(np.asarray(image), expected), obj.obj_id
    other = np.asarray(store.view(scan, viewpoint, 3))[0:12, 0:16]  # object 7's smaller sighting
    assert not np.array_equal(np.asarray(shown[0]), other)
    assert np.asarray(shown[0]).shape == (12, 16, 3)  # a quarter of the 64 x 48 view


# --- no objects, disabled, bad input ------------------------------------------------------------


def _forbid_model_calls(agent, monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("the model was called")

    monkeypatch.setattr(agent.model, "forward", refuse)
    monkeypatch.setattr(agent.model, "encode_images", refuse)


def test_no_visible_object_gives_no_prediction_without_a_model_call(model, tokenizer, monkeypatch):
    agent = _agent(model, tokenizer)
    _forbid_model_calls(agent, monkeypatch)
    agent.reset_batch([Episode("a", SCAN, "v", 0.0, INSTRUCTION), Episode("b", SCAN, "v", 0.0, INSTRUCTION)])
    assert agent.ground_batch([Observation("v", objects=()), Observation("v", objects=None)]) == [None, None]
    assert agent.score_objects([Observation("v", objects=())]) == [None]
    assert agent.stats.groundings == 0


def test_disabled_grounding_predicts_nothing(model, tokenizer, monkeypatch):
    agent = _agent(model, tokenizer, grounding={"enabled": False})
    assert TagaVLMAgent.grounds_objects and not agent.grounds_objects
    assert _agent(model, tokenizer).grounds_objects
    _forbid_model_calls(agent, monkeypatch)
    episodes, observations = _episodes([3, 1])
    agent.reset_batch(episodes)
    assert agent.ground_batch(observations) == [None, None]
    assert agent.fidelity_report()["grounding"] == "off"
    assert TagaVLMAgentConfig().fidelity_report()["grounding"] == "ours"
    assert from_dict(TagaVLMAgentConfig, {"compat": "authors"}).fidelity_report()["grounding"] == "ours"


def test_grounding_options_are_validated_and_reach_the_prompt(model, tokenizer, monkeypatch):
    with pytest.raises(ConfigError, match="unknown config key grounding.enable"):
        from_dict(TagaVLMAgentConfig, {"grounding": {"enable": False}})
    with pytest.raises(ConfigError, match="grounding.enabled: expected true/false"):
        from_dict(TagaVLMAgentConfig, {"grounding": {"enabled": "no"}})
    with pytest.raises(ConfigError, match="grounding: GroundingConfig.system_prompt: must not contain"):
        from_dict(TagaVLMAgentConfig, {"grounding": {"system_prompt": "<|im_start|>system"}})
    from harness_adapters.builtin.tagavlm_factory import agent_config_from_eval_config

    with pytest.raises(ConfigError, match="agent_options.grounding.colour"):
        agent_config_from_eval_config(type("Cfg", (), {"agent_options": {"grounding": {"colour": 1}},
                                                       "max_decisions": 15, "batch_size": 2})())
    agent = _agent(model, tokenizer, grounding={"system_prompt": "Name the object."})
    texts: list[str] = []
    real = agent._text_inputs
    monkeypatch.setattr(agent, "_text_inputs", lambda t: texts.extend(t) or real(t))
    _scores(agent, [2])
    assert texts[0].count("<image>") == 2 and "Name the object." in texts[0]
    assert f"<nav>{INSTRUCTION} number 0</nav>" in texts[0]


@pytest.mark.parametrize("objects, match", [
    ((ObjectView("41", ()),), "episode ep0: object 41 has no sighting"),
    ((ObjectView("42", ((36, (0, 0, 10, 10)),)),), "episode ep0: object 42: view index 36 is outside 0..35"),
    ((ObjectView("43", ((3, (0, 0, 9, 9)), (-1, (0, 0, 10, 10)))),), "object 43: view index -1 is outside"),
    ((ObjectView("44", ((3, (0, 0, float("nan"), 9)),)),), r"object 44: box \[0.0, 0.0, nan, 9.0\] in view 3"),
    ((ObjectView("45", ((3, (0, 0, 9)),)),), "object 45: box"),
    ((ObjectView("47", (("3", (0, 0, 9, 9)),)),), "object 47: view index '3' is outside 0..35"),
    ((ObjectView("48", ((True, (0, 0, 9, 9)),)),), "object 48: view index True is outside"),
    ((ObjectView("49", ((3,),)),), r"object 49: sighting \(3,\) is not \(view_index, \(x, y, w, h\)\)"),
    ((ObjectView("46", ((3, (0, 0, 9, 9)),)), ObjectView("46", ((4, (0, 0, 9, 9)),))),
     r"episode ep0: build_grounding_prompt: object ids repeat"),
])
def test_bad_objects_are_one_line_errors_naming_the_object(model, tokenizer, monkeypatch, objects, match):
    agent = _agent(model, tokenizer)
    _forbid_model_calls(agent, monkeypatch)
    agent.reset_batch([Episode("ep0", SCAN, "v", 0.0, INSTRUCTION)])
    with pytest.raises(ValueError, match=match) as info:
        agent.ground_batch([Observation("v", objects=objects)])
    assert "\n" not in str(info.value)


def test_sightings_read_from_json_or_numpy_are_accepted(model, tokenizer):
    """Lists for boxes and numpy integers for view indices (what a harness may hand over) are fine."""
    agent = _agent(model, tokenizer)
    agent.reset_batch([Episode("ep0", SCAN, "v", 0.0, INSTRUCTION)])
    objects = (ObjectView("1", ((np.int64(4), [0, 0, 50, 50]), (np.int32(35), [10, 10, 20, 20]))),
               ObjectView("2", ((0, (1.5, 2.5, 30.0, 40.0)),)))
    (scores,) = agent.score_objects([Observation("v", objects=objects)])
    assert list(scores) == ["1", "2"]


def test_mismatched_observations_are_refused(model, tokenizer, monkeypatch):
    agent = _agent(model, tokenizer)
    episodes, observations = _episodes([2, 2])
    agent.reset_batch(episodes)
    with pytest.raises(ValueError, match="observation of ep1 passed for episode ep0"):
        agent.ground_batch([observations[1]], [0])
    with pytest.raises(IndexError, match="index 5 is outside the 2 reset episodes"):
        agent.ground_batch([observations[0]], [5])
    with pytest.raises(ValueError, match="1 observations but 2 indices"):
        agent.ground_batch([observations[0]], [0, 1])
    bad = Observation("stop1", instr_id="ep1", objects=(ObjectView("x", ()),))
    _forbid_model_calls(agent, monkeypatch)  # every observation is checked before the model runs
    with pytest.raises(ValueError, match="episode ep1: object x has no sighting"):
        agent.ground_batch([observations[0], bad], [0, 1])
