"""TagaVLMAgent with a tiny random model: scoring, batching, caching, budget, decoding modes."""
from __future__ import annotations

import hashlib
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from harness_adapters.demo.pipeline import torch_threads
from harness_adapters.duet import TagaVLMDuetAgent
from tagavlm_plugin.agent import STOP_KEY, TagaVLMAgent, TagaVLMAgentConfig, load_agent_config
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS, Episode
from tagavlm_plugin.config_utils import ConfigError, from_dict, to_dict
from tagavlm_plugin.image_stores import ImageStore
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config
from tagavlm_plugin.prompt import (
    NODE_ANSWER_TEMPLATE,
    STOP_ANSWER,
    PromptConfig,
    build_prompt,
    default_system_prompt,
)
from tagavlm_plugin.tokenization import train_tiny_tokenizer
from tests.adapters.fake_duet_env import FakeDuetEnv

TINY_TOKENIZER_VOCAB = 300
"""Below the tiny model's vocabulary (320) and its image placeholder id (319)."""
STOP_PENALTY = 40.0
"""Logit removed from the token that starts spelling ``stop``, so random models walk a while."""
N_EPISODES = 6


class RandomImageStore(ImageStore):
    """Deterministic noise images per (scan, viewpoint[, view]); panoramas are wide strips."""

    def _image(self, key: tuple, size: tuple[int, int]) -> Image.Image:
        seed = int(hashlib.md5(repr(key).encode()).hexdigest()[:8], 16)
        return Image.fromarray(np.random.default_rng(seed).integers(0, 256, (*size, 3), dtype=np.uint8))

    def panorama(self, scan, viewpoint):
        return self._image((scan, viewpoint), (16, 64))

    def view(self, scan, viewpoint, view_index):
        return self._image((scan, viewpoint, view_index), (24, 32))


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    """Tiny models are latency-bound: one thread avoids oversubscribing a shared CPU."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def tokenizer():
    texts = [default_system_prompt(PromptConfig()), default_system_prompt(PromptConfig(layout="images_first")),
             "historical observation current observation candidate observation walk from to number map node is "
             "connected with nodes " + " ".join(NODE_ANSWER_TEMPLATE.format(index=i) for i in range(30))]
    return train_tiny_tokenizer(texts, vocab_size=TINY_TOKENIZER_VOCAB)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval()


def _penalise_stop(model, tokenizer) -> None:
    """Lower the logit of the token where ``<stop>`` and ``<node>`` part ways, on every forward."""
    stop_ids = tokenizer.encode(STOP_ANSWER, add_special_tokens=False)
    node_ids = tokenizer.encode("<node>", add_special_tokens=False)
    first_diff = next(a for a, b in zip(stop_ids, node_ids) if a != b)

    def penalise(module, args, output):
        output = output.clone()
        output[..., first_diff] -= STOP_PENALTY
        return output

    model.lm_head.register_forward_hook(penalise)


@pytest.fixture(scope="module")
def reluctant_model(tokenizer):
    """The tiny model made to avoid stopping: multi-step episodes from random weights."""
    torch.manual_seed(0)
    m = TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval()
    _penalise_stop(m, tokenizer)
    return m


def _agent(model, tokenizer, **options) -> TagaVLMAgent:
    return TagaVLMAgent(from_dict(TagaVLMAgentConfig, options), model, tokenizer, RandomImageStore())


def _run(agent, batch_size: int = 4, n_episodes: int = N_EPISODES):
    env = FakeDuetEnv(batch_size=batch_size, n_episodes=n_episodes)
    duet = TagaVLMDuetAgent(SimpleNamespace(max_action_len=agent.max_decisions), env, agent=agent)
    duet.test()
    return env, {r["instr_id"]: (r["trajectory"], r["details"]["scores"]) for r in duet.get_results(True)}


def _first_observation(env: FakeDuetEnv, k: int = 0) -> tuple[Episode, dict]:
    ob = env.reset()[k]
    return Episode(ob["instr_id"], ob["scan"], ob["viewpoint"], ob["heading"], ob["instruction"]), ob


def test_scores_are_a_distribution_over_the_valid_action_space(reluctant_model, tokenizer):
    agent = _agent(reluctant_model, tokenizer, max_decisions=4)
    env, results = _run(agent)
    decisions = 0
    for item in env.data:
        traj, scores = results[item["instr_id"]]
        assert len(scores) >= len(traj) - 1
        for step, s in enumerate(scores):
            assert sum(s.values()) == pytest.approx(1.0, abs=1e-9)
            assert all(p > 0 for p in s.values())
            standing = traj[step][-1] if step < len(traj) else traj[-1][-1]
            assert STOP_KEY in s and standing not in s
            decisions += 1
    assert decisions > len(env.data), "the reluctant model should take several decisions per episode"


def test_action_space_keys_equal_the_map_nodes_but_the_current_one(model, tokenizer):
    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    episode, ob = _first_observation(env)
    agent = _agent(model, tokenizer)
    agent.reset(episode)
    action = agent.act(ob)
    topo = agent._states[0].topo_map
    assert set(action.scores) == {STOP_KEY} | (set(topo.node_order()) - {ob["viewpoint"]})
    local = _agent(model, tokenizer, prompt={"action_space": "local"})
    local.reset(episode)
    assert set(local.act(ob).scores) == {STOP_KEY} | {c["viewpointId"] for c in ob["candidate"]}


def test_constrained_scores_equal_full_sequence_scoring_without_cache(model, tokenizer):
    """The KV-cache continuation trick must give exactly the probabilities of scoring each answer whole."""
    env = FakeDuetEnv(batch_size=2, n_episodes=2)
    obs = env.reset()
    agent = _agent(model, tokenizer, batch_size=2, continuation_batch_size=3)
    agent.reset_batch([Episode(o["instr_id"], o["scan"], o["viewpoint"], o["heading"], o["instruction"]) for o in obs])
    actions = agent.act_batch(obs)
    for st, action in zip(agent._states, actions):
        prompt = build_prompt(st.episode.instruction, st.topo_map)
        features = torch.stack([st.visual_tokens[node.image] for node in prompt.nodes])  # (N, T, H)
        prompt_ids = agent.processor.encode_text(prompt.text)
        logps = {}
        for answer, target in prompt.valid_actions.items():
            answer_ids = tokenizer.encode(answer + "<|im_end|>", add_special_tokens=False)
            ids = torch.tensor([prompt_ids + answer_ids])
            with torch.no_grad():
                out = model(input_ids=ids, image_features=features,
                            node_distances=torch.from_numpy(prompt.node_distances).float()[None])
            logp = out.logits[0, -len(answer_ids) - 1:-1].float().log_softmax(-1)  # (A, V)
            logps[STOP_KEY if target is None else target] = float(logp[torch.arange(len(answer_ids)), answer_ids].sum())
        expected = torch.tensor(list(logps.values()), dtype=torch.float64).softmax(0)
        got = torch.tensor([action.scores[k] for k in logps], dtype=torch.float64)
        assert torch.allclose(got, expected, atol=1e-5), (got, expected)


def test_batch_size_does_not_change_decisions(reluctant_model, tokenizer):
    _, one = _run(_agent(reluctant_model, tokenizer, batch_size=1, max_decisions=4))
    _, four = _run(_agent(reluctant_model, tokenizer, batch_size=4, max_decisions=4))
    assert {k: v[0] for k, v in one.items()} == {k: v[0] for k, v in four.items()}
    for k in one:
        for a, b in zip(one[k][1], four[k][1]):
            assert a.keys() == b.keys()
            assert max(abs(a[x] - b[x]) for x in a) < 1e-4


def test_visual_cache_encodes_each_node_image_once_and_changes_nothing(reluctant_model, tokenizer):
    cached = _agent(reluctant_model, tokenizer, max_decisions=4)
    _, with_cache = _run(cached)
    uncached = _agent(reluctant_model, tokenizer, max_decisions=4, visual_cache=False)
    _, without = _run(uncached)
    assert {k: v[0] for k, v in with_cache.items()} == {k: v[0] for k, v in without.items()}
    assert cached.stats.image_lookups == uncached.stats.image_lookups
    assert cached.stats.image_cache_hits > 0 and uncached.stats.image_cache_hits == 0
    assert cached.stats.images_encoded < uncached.stats.images_encoded


def test_each_distinct_node_image_is_encoded_once_per_episode(reluctant_model, tokenizer, monkeypatch):
    agent = _agent(reluctant_model, tokenizer, max_decisions=4, batch_size=1)
    encoded: list[int] = []
    real = agent.model.encode_images
    monkeypatch.setattr(agent.model, "encode_images",
                        lambda pixels, **kw: encoded.append(len(pixels)) or real(pixels, **kw))
    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    episode, ob = _first_observation(env)
    agent.reset(episode)
    specs = set()
    for _ in range(4):
        action = agent.act(ob)
        nodes = build_prompt(episode.instruction, agent._states[0].topo_map).nodes
        specs |= {node.image for node in nodes}
        assert set(agent._states[0].visual_tokens) == {node.image for node in nodes}  # stale specs dropped
        if action.stop:
            break
        env.env.sims[0].newEpisode([ob["scan"]], [action.path[-1]], [0.0], [0.0])
        ob = env._get_obs()[0]
    assert sum(encoded) == len(specs) == agent.stats.images_encoded


def test_budget_fallback_goes_to_the_node_most_likely_to_be_the_goal(reluctant_model, tokenizer):
    budget = 3
    env, results = _run(_agent(reluctant_model, tokenizer, max_decisions=budget))
    fallbacks = 0
    for item in env.data:
        traj, scores = results[item["instr_id"]]
        assert len(traj) - 1 <= budget
        if len(scores) < budget:
            continue
        stood = [traj[k][-1] for k in range(budget)]  # where each decision was taken
        best: dict[str, float] = {}
        for vp, s in zip(stood, scores):
            best[vp] = max(best.get(vp, 0.0), s[STOP_KEY])
        assert traj[-1][-1] == max(best, key=best.get)
        fallbacks += 1
    assert fallbacks > 0


def test_authors_fallback_walks_back_to_the_start(reluctant_model, tokenizer):
    budget = 3
    env, results = _run(_agent(reluctant_model, tokenizer, max_decisions=budget, budget_fallback="authors"))
    ended_by_budget = 0
    for item in env.data:
        traj, scores = results[item["instr_id"]]
        if len(scores) == budget:
            assert traj[-1][-1] == item["path"][0]
            ended_by_budget += 1
    assert ended_by_budget > 0


def test_generate_mode_parses_answers_and_turns_invalid_ones_into_stop(model, tokenizer, monkeypatch):
    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    episode, ob = _first_observation(env)
    agent = _agent(model, tokenizer, decode="generate", budget_fallback="authors")
    agent.reset(episode)
    action = agent.act(ob)  # the real generate path on the tiny model
    assert action.scores is None

    def fake_generate(answer):
        def generate(input_ids, **kwargs):
            new = torch.tensor([tokenizer.encode(answer, add_special_tokens=False)] * input_ids.shape[0])
            return torch.cat([input_ids, new], dim=1)
        return generate

    first_candidate = ob["candidate"][0]["viewpointId"]
    for answer, expected_stop in (("<node>99</node>", True), ("I am lost", True), ("<node>2</node>", False)):
        agent.reset(episode)
        monkeypatch.setattr(agent.model, "generate", fake_generate(answer))
        action = agent.act(ob)
        assert action.stop is expected_stop, answer
    assert action.path == [agent._states[0].topo_map.node_order()[1]]
    assert first_candidate in agent._states[0].topo_map


def test_privileged_keys_are_never_read(model, tokenizer):
    class Guarded(dict):
        def __getitem__(self, key):
            assert key not in PRIVILEGED_KEYS, f"agent read {key}"
            return super().__getitem__(key)

        def get(self, key, default=None):
            assert key not in PRIVILEGED_KEYS, f"agent read {key}"
            return super().get(key, default)

    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    episode, ob = _first_observation(env)
    agent = _agent(model, tokenizer)
    agent.reset(episode)
    agent.act(Guarded(ob))


def test_ablation_variants_run_and_star_changes_scores(model, tokenizer):
    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    episode, ob = _first_observation(env)
    scores = {}
    for name, options in {"default": {}, "no_star": {"use_star": False},
                          "images_first": {"prompt": {"layout": "images_first"}},
                          "text_map": {"prompt": {"text_map": True}}}.items():
        agent = _agent(model, tokenizer, **options)
        agent.reset(episode)
        scores[name] = agent.act(ob).scores
        assert sum(scores[name].values()) == pytest.approx(1.0)
    assert scores["default"] != scores["no_star"]


def test_moved_elsewhere_and_mismatched_episode_are_errors(model, tokenizer):
    env = FakeDuetEnv(batch_size=2, n_episodes=2)
    obs = env.reset()
    agent = _agent(model, tokenizer)
    agent.reset(Episode(obs[0]["instr_id"], obs[0]["scan"], obs[0]["viewpoint"], 0.0, obs[0]["instruction"]))
    with pytest.raises(ValueError, match="indices do not match"):
        agent.act(obs[1])
    with pytest.raises(KeyError, match="candidate"):
        agent.act({k: v for k, v in obs[0].items() if k != "candidate"})


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="decode"):
        from_dict(TagaVLMAgentConfig, {"decode": "beam"})
    with pytest.raises(ConfigError, match="budget_fallback"):
        from_dict(TagaVLMAgentConfig, {"decode": "generate"})
    with pytest.raises(ConfigError, match="batch_size"):
        from_dict(TagaVLMAgentConfig, {"batch_size": 0})
    with pytest.raises(ConfigError, match="unknown config key prompt.layot"):
        from_dict(TagaVLMAgentConfig, {"prompt": {"layot": "interleaved"}})
    with pytest.raises(ConfigError, match="checkpoint"):
        TagaVLMAgent.from_config(TagaVLMAgentConfig())
    eval_yaml = tmp_path / "eval.yaml"
    eval_yaml.write_text("agent: tagavlm\nagent_options:\n  decode: generate\n  budget_fallback: authors\n")
    cfg = load_agent_config(eval_yaml, ["max_decisions=7"])
    assert (cfg.decode, cfg.budget_fallback, cfg.max_decisions) == ("generate", "authors", 7)


# --- on the built-in harness ------------------------------------------------------------------

BUILTIN_BUDGET = 4


@pytest.fixture(scope="module")
def synthetic_world(tmp_path_factory):
    from harness_adapters.synthetic.world import WorldConfig, generate_world

    return generate_world(tmp_path_factory.mktemp("world"),
                          WorldConfig(seen_houses=1, unseen_houses=1, train_paths_per_house=1, val_paths_per_house=2))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, model, tokenizer):
    folder = tmp_path_factory.mktemp("tiny_tagavlm")
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return folder


def _builtin_run(env_factory, agent, items, batch_size):
    from harness_adapters.builtin.runner import run_episodes

    env = env_factory(batch_size)
    return {r.instr_id: (r.trajectory, r.scores) for r in run_episodes(env, agent, items, BUILTIN_BUDGET)}


def test_registered_tagavlm_runs_whole_episodes_on_the_synthetic_world(synthetic_world, checkpoint, tokenizer):
    """Checkpoint on disk -> eval config -> ``build_agent('tagavlm')`` -> built-in runner, batch 1 == batch 4."""
    from harness_adapters.builtin.agents import build_agent
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.episodes import load_episodes
    from harness_adapters.builtin.evaluate import EvalConfig

    root = synthetic_world.root
    options = {"checkpoint": str(checkpoint), "image_store": to_dict(synthetic_world.image_store_config())}
    items = load_episodes(root, "val_unseen")
    runs = {}
    for batch_size in (1, 4):
        cfg = EvalConfig(agent="tagavlm", split="val_unseen", data_dir=root, batch_size=batch_size,
                         max_decisions=BUILTIN_BUDGET, agent_options=options)
        env = R2RBatchEnv(root, "val_unseen", batch_size=batch_size)
        agent = build_agent("tagavlm", cfg, env)
        assert isinstance(agent, TagaVLMAgent) and agent.config.batch_size == batch_size
        _penalise_stop(agent.model, tokenizer)
        runs[batch_size] = _builtin_run(lambda b: env, agent, items, batch_size)
    assert {k: v[0] for k, v in runs[1].items()} == {k: v[0] for k, v in runs[4].items()}
    assert max(len(traj) for traj, _ in runs[1].values()) > 2, "episodes should take several decisions"
    for traj, scores in runs[4].values():
        assert all(abs(sum(s.values()) - 1.0) < 1e-9 for s in scores)


def test_registered_factory_names_bad_agent_options():
    from harness_adapters.builtin.tagavlm_factory import agent_config_from_eval_config

    with pytest.raises(ConfigError, match="agent_options.decode"):
        agent_config_from_eval_config(SimpleNamespace(agent_options={"decode": "beam"}, max_decisions=15, batch_size=2))
    with pytest.raises(ConfigError, match="agent_options.max_decisions"):
        agent_config_from_eval_config(SimpleNamespace(agent_options={"max_decisions": 20}, max_decisions=15,
                                                      batch_size=2))
    cfg = agent_config_from_eval_config(SimpleNamespace(agent_options={}, max_decisions=9, batch_size=3))
    assert (cfg.max_decisions, cfg.batch_size) == (9, 3)


def test_real_connectivity_batch_1_and_4_and_duet_adapter_agree(data_dir, reluctant_model, tokenizer):
    """Real val_unseen episodes, random images: built-in runner at batch 1 and 4, and the DUET adapter."""
    from harness_adapters.builtin.connectivity import Connectivity
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.episodes import load_episodes

    connectivity = Connectivity(data_dir)
    items = load_episodes(data_dir, "val_unseen")[:6]

    def env_factory(batch_size):
        return R2RBatchEnv(data_dir, "val_unseen", batch_size=batch_size, connectivity=connectivity,
                           episodes=list(items))

    one = _builtin_run(env_factory, _agent(reluctant_model, tokenizer, batch_size=1, max_decisions=BUILTIN_BUDGET),
                       items, 1)
    four = _builtin_run(env_factory, _agent(reluctant_model, tokenizer, batch_size=4, max_decisions=BUILTIN_BUDGET),
                        items, 4)
    assert {k: v[0] for k, v in one.items()} == {k: v[0] for k, v in four.items()}
    duet = TagaVLMDuetAgent(SimpleNamespace(max_action_len=BUILTIN_BUDGET), env_factory(4),
                            agent=_agent(reluctant_model, tokenizer, batch_size=4, max_decisions=BUILTIN_BUDGET))
    duet.test()
    assert {r["instr_id"]: r["trajectory"] for r in duet.get_results()} == {k: v[0] for k, v in one.items()}
    for item in items:
        flat = [vp for step in one[item["instr_id"]][0] for vp in step]
        assert flat[0] == item["path"][0]
        assert all(connectivity.graph(item["scan"]).is_edge(a, b) for a, b in zip(flat, flat[1:]))
    assert max(len(traj) for traj, _ in one.values()) > 2


def test_duet_adapter_builds_tagavlm_from_args(tmp_path, checkpoint):
    """DUET's way in: ``TagaVLMDuetAgent(args, env)`` with ``args.tagavlm_config`` naming an eval config."""
    env = FakeDuetEnv(batch_size=2, n_episodes=2)
    views = tmp_path / "views"
    for scan, graph in env.graphs.items():
        for vp in graph:
            folder = views / scan / vp
            folder.mkdir(parents=True)
            for view in range(36):
                RandomImageStore()._image((scan, vp, view), (6, 8)).save(folder / f"{view}.png")
    config = tmp_path / "eval.yaml"
    config.write_text(f"agent: tagavlm\nagent_options:\n  checkpoint: {checkpoint}\n"
                      f"  image_store: {{kind: stitched, path: {views}, ext: png}}\n")
    args = SimpleNamespace(tagavlm_config=str(config), tagavlm_set=["max_decisions=3"], max_action_len=3)
    duet = TagaVLMDuetAgent(args, env)
    assert isinstance(duet.agent, TagaVLMAgent) and duet.agent.max_decisions == 3
    duet.test()
    results = duet.get_results()
    assert {r["instr_id"] for r in results} == {item["instr_id"] for item in env.data}
    assert all(r["trajectory"][0] == [item["path"][0]] for r, item in zip(results, env.data))
