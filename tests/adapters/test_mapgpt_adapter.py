"""The MapGPT adapter: rotate-then-move simulator actions, hop by hop, against the fake env."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from harness_adapters.duet import TagaVLMDuetAgent
from harness_adapters.mapgpt import TagaVLMMapGPTAgent
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS
from tagavlm_plugin.constants import VIEWS_PER_ROW
from tests.adapters.fake_duet_env import FakeDuetEnv, FrontierAgent

N_EPISODES = 8
IMG_ROOT = "/images"


def _run(adapter_cls, strip: bool = False, batch_size: int = 1):
    env = FakeDuetEnv(batch_size=batch_size, n_episodes=N_EPISODES, strip_privileged=strip, img_root=IMG_ROOT)
    adapter = adapter_cls(SimpleNamespace(max_action_len=15), env, agent=FrontierAgent())
    adapter.test(use_dropout=False, feedback="argmax", iters=None)
    return env, adapter, {r["instr_id"]: r["trajectory"] for r in adapter.get_results()}


def test_trajectories_equal_the_duet_adapter_and_follow_edges():
    env, _, mapgpt = _run(TagaVLMMapGPTAgent)
    _, _, duet = _run(TagaVLMDuetAgent)
    assert mapgpt == duet
    assert sum(len(step) > 1 for traj in mapgpt.values() for step in traj[1:]) > 0
    for item in env.data:
        flat = [vp for step in mapgpt[item["instr_id"]] for vp in step]
        assert flat[0] == item["path"][0]
        assert all(env.graphs[item["scan"]].has_edge(a, b) for a, b in zip(flat, flat[1:]))


def test_moves_are_rotations_then_one_step_per_hop():
    env, _, got = _run(TagaVLMMapGPTAgent)
    calls = env.env.sims[0].calls
    # after the episode start, the simulator is only ever turned and stepped, never teleported
    per_episode, current = [], None
    for call in calls:
        if call[0] == "newEpisode":
            current = []
            per_episode.append(current)
        else:
            current.append(call[1:])
    for item, actions in zip(env.data, per_episode):
        hops = sum(len(step) for step in got[item["instr_id"]][1:])
        steps = [a for a in actions if a[0] > 0]
        assert len(steps) == hops
        turns_since_step = 0
        for index, heading, elevation in actions:
            assert (index > 0) + (heading != 0) + (elevation != 0) == 1, "one kind of action per makeAction"
            assert abs(heading) <= 1 and abs(elevation) <= 1
            if index > 0:
                # at most two elevation changes and half a turn before each step
                assert turns_since_step <= 2 + VIEWS_PER_ROW // 2
                turns_since_step = 0
            else:
                turns_since_step += 1


def test_candidates_carry_image_paths_and_privileged_keys_are_not_needed():
    env = FakeDuetEnv(batch_size=1, n_episodes=1, img_root=IMG_ROOT)
    cand = env.reset()[0]["candidate"][0]
    assert cand["image"] == f"{IMG_ROOT}/{cand['scanId']}/{env.batch[0]['path'][0]}/{cand['pointId']}.jpg"
    _, adapter, with_keys = _run(TagaVLMMapGPTAgent)
    assert not adapter.agent.observed_keys & set(PRIVILEGED_KEYS)
    _, _, stripped = _run(TagaVLMMapGPTAgent, strip=True)
    assert stripped == with_keys


def test_larger_batches_give_the_same_trajectories():
    _, _, one = _run(TagaVLMMapGPTAgent)
    _, _, three = _run(TagaVLMMapGPTAgent, batch_size=3)
    assert one == three


def test_training_rollouts_are_refused():
    env = FakeDuetEnv(batch_size=1, n_episodes=1, img_root=IMG_ROOT)
    adapter = TagaVLMMapGPTAgent(SimpleNamespace(), env, agent=FrontierAgent())
    with pytest.raises(ValueError, match="train_ml/train_rl"):
        adapter.rollout(train_rl=True)
    with pytest.raises(ValueError, match="reset=False"):
        adapter.rollout(reset=False)


def test_evaluate_passes_the_split_name_like_mapgpt():
    env = FakeDuetEnv(batch_size=1, n_episodes=2, img_root=IMG_ROOT)
    env.name = "val_unseen"
    calls = []
    env.eval_metrics = lambda preds, dataset: calls.append((len(preds), dataset)) or ({}, {})
    TagaVLMMapGPTAgent(SimpleNamespace(), env, agent=FrontierAgent()).evaluate()
    assert calls == [(2, "val_unseen")]


def test_on_the_builtin_simulator_it_walks_what_the_builtin_runner_walks(data_dir):
    """Real connectivity: MapGPT-style turning and stepping on the built-in MatterSim-style sims."""
    from harness_adapters.builtin.connectivity import Connectivity
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.episodes import load_episodes
    from harness_adapters.builtin.runner import run_episodes

    connectivity = Connectivity(data_dir)
    items = load_episodes(data_dir, "val_seen")[:6]
    runner_env = R2RBatchEnv(data_dir, "val_seen", batch_size=1, connectivity=connectivity, episodes=items)
    expected = {r.instr_id: r.trajectory for r in run_episodes(runner_env, FrontierAgent(), items)}
    env = R2RBatchEnv(data_dir, "val_seen", batch_size=1, connectivity=connectivity, episodes=list(items))
    adapter = TagaVLMMapGPTAgent(SimpleNamespace(max_action_len=15), env, agent=FrontierAgent())
    adapter.test()
    assert {r["instr_id"]: r["trajectory"] for r in adapter.get_results()} == expected
    assert sum(len(step) > 1 for traj in expected.values() for step in traj[1:]) > 0
