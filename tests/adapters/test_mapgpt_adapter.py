"""The MapGPT adapter: MapGPT's evaluation contract (``main_gpt`` -> ``test(args=...)`` -> ``rollout``)
against a replica of MapGPT's control flow, and rotate-then-move simulator actions, hop by hop."""
from __future__ import annotations

import json
import sys
from types import SimpleNamespace

import pytest

from harness_adapters.builtin.baselines import RandomAgent
from harness_adapters.duet import TagaVLMDuetAgent
from harness_adapters.mapgpt import TagaVLMMapGPTAgent
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS
from tagavlm_plugin.constants import VIEWS_PER_ROW
from tests.adapters.fake_duet_env import FakeDuetEnv, FrontierAgent
from tests.adapters.fake_mapgpt_env import CASE_PREFIX, FakeMapGPTEnv, ReplicaGPTAgent, mapgpt_args, replica_main_gpt

N_EPISODES = 8
IMG_ROOT = "/images"
RANDOM_SEED = 3
MAPGPT_LINES = ("Current case  -", "All cases  -", "eval ")
"""What MapGPT's evaluation prints (the lines compared between MapGPT's agent and ours)."""


def _run(tmp_path, adapter_cls, strip: bool = False, batch_size: int = 1):
    """The whole split through one adapter (MapGPT's ``test(args=...)`` or DUET's ``test()``)."""
    env = FakeMapGPTEnv(batch_size=batch_size, n_episodes=N_EPISODES, strip_privileged=strip, img_root=IMG_ROOT)
    adapter = adapter_cls(SimpleNamespace(max_action_len=15), env, agent=FrontierAgent())
    if adapter_cls is TagaVLMMapGPTAgent:
        adapter.test(args=mapgpt_args(tmp_path / f"{strip}_{batch_size}"))
    else:
        adapter.test(use_dropout=False, feedback="argmax", iters=None)
    return env, adapter, {r["instr_id"]: r["trajectory"] for r in adapter.get_results()}


def _main_gpt(tmp_path, name: str, agent_class, envs=None, capsys=None, **agent_kwargs):
    """One MapGPT run (``main_gpt.valid``) with ``--save_pred``: (stdout lines, valid.txt, case files, preds)."""
    args = mapgpt_args(tmp_path / name, save_pred=True)
    envs = envs or {"val_unseen": FakeMapGPTEnv(n_episodes=N_EPISODES)}
    preds = replica_main_gpt(args, envs, agent_class, **agent_kwargs)
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith(MAPGPT_LINES)]
    record = (tmp_path / name / "logs" / "valid.txt").read_text()
    cases = {f.name: json.loads(f.read_text()) for f in sorted((tmp_path / name / "preds").glob(f"{CASE_PREFIX}*"))}
    return printed, record, cases, preds


def test_main_gpt_prints_and_saves_exactly_what_mapgpt_does_for_its_own_agent(tmp_path, capsys):
    """Same decisions through MapGPT's own agent and through ours: same prints, record, case files, results."""
    theirs = _main_gpt(tmp_path, "gpt", ReplicaGPTAgent, capsys=capsys, policy=RandomAgent(seed=RANDOM_SEED))
    ours = _main_gpt(tmp_path, "tagavlm", TagaVLMMapGPTAgent, capsys=capsys, agent=RandomAgent(seed=RANDOM_SEED))
    assert ours == theirs
    printed, record, cases, preds = ours
    assert sum(line.startswith("Current case") for line in printed) == N_EPISODES
    assert record.startswith("All cases  -  steps: ") and "  sr: " in record and "  spl: " in record
    assert len(cases) == N_EPISODES and len(preds) == N_EPISODES
    assert all(set(p) == {"instr_id", "trajectory", "a_t"} for p in preds)
    assert all(set(c) == {"instr_id", "trajectory", "a_t", "scan", "gt_traj", "evaluation"} for c in cases.values())
    assert any(len(p["trajectory"]) > 2 for p in preds), "the random walk should move"


def test_metrics_of_the_run_are_the_envs_own_on_every_result(tmp_path, capsys):
    """Multi-hop global actions: the record line and every case's evaluation equal env.eval_metrics."""
    env = FakeMapGPTEnv(n_episodes=N_EPISODES)
    printed, record, cases, preds = _main_gpt(tmp_path, "run", TagaVLMMapGPTAgent, envs={"val_unseen": env},
                                              capsys=capsys, agent=FrontierAgent())
    assert any(len(step) > 1 for p in preds for step in p["trajectory"][1:])
    summary, per_episode = env.eval_metrics(preds, "r2r")
    assert record == "All cases  -" + "".join("  %s: %.2f" % kv for kv in summary.items()) + "\n\n"
    assert printed[-2:] == ["eval %d predictions" % N_EPISODES, record.rstrip("\n")]
    for k, pred in enumerate(preds):
        case = cases[f"{CASE_PREFIX}{pred['instr_id']}.json"]
        assert case["trajectory"] == pred["trajectory"] and case["scan"] == env.gt_trajs[pred["instr_id"]][0]
        assert case["evaluation"]["nav_error"] == [per_episode["nav_error"][k]]
        # a_t: 0 = stop, k = the k-th candidate; one entry per decision, the stop last
        assert list(pred["a_t"].values())[-1] == 0 or len(pred["a_t"]) == 15
        assert len(pred["a_t"]) == len(pred["trajectory"]) - 1 + (list(pred["a_t"].values())[-1] == 0)
        assert all(a > 0 for a in list(pred["a_t"].values())[:len(pred["trajectory"]) - 1])


def test_without_save_pred_only_the_record_is_written_and_detailed_output_adds_details(tmp_path, capsys):
    args = mapgpt_args(tmp_path / "run", detailed_output=True)
    preds = replica_main_gpt(args, {"val_unseen": FakeMapGPTEnv(n_episodes=3)}, TagaVLMMapGPTAgent,
                             agent=FrontierAgent())
    assert list((tmp_path / "run" / "preds").iterdir()) == []
    assert (tmp_path / "run" / "logs" / "valid.txt").read_text().startswith("All cases  -")
    assert all(set(p) == {"instr_id", "trajectory", "a_t", "details"} for p in preds)


def test_one_agent_across_splits_and_a_finished_split_is_skipped(tmp_path, capsys):
    """main_gpt builds the agent once; each split is evaluated on its own env (its scans, its metrics)."""
    envs = {"val_seen": FakeMapGPTEnv(n_episodes=3, name="val_seen", scan_prefix="seen"),
            "val_unseen": FakeMapGPTEnv(n_episodes=5, name="val_unseen", scan_prefix="unseen")}
    _, record, cases, preds = _main_gpt(tmp_path, "run", TagaVLMMapGPTAgent, envs=envs, capsys=capsys,
                                        agent=lambda env: RandomAgent(seed=RANDOM_SEED))
    assert record.count("All cases") == 2
    # case files are named by instr_id alone (real splits have distinct path ids; these fakes do not)
    assert len(cases) == 5 and all(case["scan"].startswith("unseen") for case in cases.values())
    assert {p["instr_id"] for p in preds} == {x["instr_id"] for x in envs["val_unseen"].data}
    args = mapgpt_args(tmp_path / "run")
    (tmp_path / "run" / "preds" / "submit_val_seen.json").write_text("[]")
    envs["val_seen"].eval_calls.clear()
    replica_main_gpt(args, envs, TagaVLMMapGPTAgent, agent=FrontierAgent())
    assert envs["val_seen"].eval_calls == [] and "Path already exists..." in capsys.readouterr().out


def test_agent_named_on_mapgpts_command_line(tmp_path, capsys, monkeypatch):
    """MapGPT's parser drops unknown flags; the adapter reads --tagavlm_agent/--tagavlm_set from argv."""
    monkeypatch.setattr(sys, "argv", ["vln/main_gpt.py", "--llm", "gpt-4o-2024-05-13", "--tagavlm_agent", "random",
                                      "--tagavlm_set", "max_moves=2", f"seed={RANDOM_SEED}", "--save_pred"])
    named = _main_gpt(tmp_path, "named", TagaVLMMapGPTAgent, capsys=capsys)
    given = _main_gpt(tmp_path, "given", TagaVLMMapGPTAgent, capsys=capsys,
                      agent=RandomAgent(seed=RANDOM_SEED, max_moves=2))
    assert named == given
    assert max(len(p["trajectory"]) for p in named[3]) == 1 + 2


def test_missing_log_dir_is_a_clear_error():
    adapter = TagaVLMMapGPTAgent(SimpleNamespace(), FakeMapGPTEnv(n_episodes=1), agent=FrontierAgent())
    with pytest.raises(ValueError, match="args.log_dir"):
        adapter.test(args=SimpleNamespace(dataset="r2r"))


def test_trajectories_equal_the_duet_adapter_and_follow_edges(tmp_path):
    env, _, mapgpt = _run(tmp_path, TagaVLMMapGPTAgent)
    _, _, duet = _run(tmp_path, TagaVLMDuetAgent)
    assert mapgpt == duet
    assert sum(len(step) > 1 for traj in mapgpt.values() for step in traj[1:]) > 0
    for item in env.data:
        flat = [vp for step in mapgpt[item["instr_id"]] for vp in step]
        assert flat[0] == item["path"][0]
        assert all(env.graphs[item["scan"]].has_edge(a, b) for a, b in zip(flat, flat[1:]))


def test_moves_are_rotations_then_one_step_per_hop(tmp_path):
    env, _, got = _run(tmp_path, TagaVLMMapGPTAgent)
    calls = env.env.sims[0].calls
    # after the episode start, the simulator is only ever turned and stepped, never teleported
    per_episode, current = [], None
    for call in calls:
        if call[0] == "newEpisode":
            current = []
            per_episode.append(current)
        else:
            current.append(call[1:])
    for item, actions in zip(env.original_data, per_episode):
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


def test_candidates_carry_image_paths_and_privileged_keys_are_not_needed(tmp_path):
    env = FakeDuetEnv(batch_size=1, n_episodes=1, img_root=IMG_ROOT)
    cand = env.reset()[0]["candidate"][0]
    assert cand["image"] == f"{IMG_ROOT}/{cand['scanId']}/{env.batch[0]['path'][0]}/{cand['pointId']}.jpg"
    _, adapter, with_keys = _run(tmp_path, TagaVLMMapGPTAgent)
    assert not adapter.agent.observed_keys & set(PRIVILEGED_KEYS)
    _, _, stripped = _run(tmp_path, TagaVLMMapGPTAgent, strip=True)
    assert stripped == with_keys


def test_larger_batches_give_the_same_trajectories(tmp_path):
    _, _, one = _run(tmp_path, TagaVLMMapGPTAgent)
    _, _, three = _run(tmp_path, TagaVLMMapGPTAgent, batch_size=3)
    assert one == three


def test_training_rollouts_are_refused():
    env = FakeDuetEnv(batch_size=1, n_episodes=1, img_root=IMG_ROOT)
    adapter = TagaVLMMapGPTAgent(SimpleNamespace(), env, agent=FrontierAgent())
    with pytest.raises(ValueError, match="train_ml/train_rl"):
        adapter.rollout(train_rl=True)
    with pytest.raises(ValueError, match="reset=False"):
        adapter.rollout(reset=False)


def test_evaluate_passes_mapgpts_dataset_argument(tmp_path, capsys):
    """MapGPT calls ``env.eval_metrics(preds, args.dataset)``: the dataset name, not the split."""
    env = FakeMapGPTEnv(n_episodes=2)
    args = mapgpt_args(tmp_path / "run", dataset="r4r")
    summary, per_episode = TagaVLMMapGPTAgent(args, env, agent=FrontierAgent()).evaluate()
    assert env.eval_calls == [(1, "r4r"), (1, "r4r"), (2, "r4r"), (2, "r4r")]
    assert len(per_episode["instr_id"]) == 2 and "spl" in summary


def test_on_the_builtin_simulator_it_walks_what_the_builtin_runner_walks(data_dir, tmp_path, capsys):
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
    duet_style_metrics = env.eval_metrics
    env.eval_metrics = lambda preds, dataset: duet_style_metrics(preds)  # MapGPT's takes the dataset too
    adapter = TagaVLMMapGPTAgent(SimpleNamespace(max_action_len=15), env, agent=FrontierAgent())
    adapter.test(args=mapgpt_args(tmp_path / "run"))
    assert {r["instr_id"]: r["trajectory"] for r in adapter.get_results()} == expected
    assert (tmp_path / "run" / "logs" / "valid.txt").read_text().startswith("All cases  -")
    assert sum(len(step) > 1 for traj in expected.values() for step in traj[1:]) > 0
