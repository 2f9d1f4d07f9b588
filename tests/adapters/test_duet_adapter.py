"""The DUET adapter against a fake DUET env (DESIGN §3) and, when data is present, the built-in harness."""
from __future__ import annotations

import math
import sys
from types import SimpleNamespace

import pytest

from harness_adapters.builtin.baselines import RandomAgent, ShortestAgent
from harness_adapters.duet import CurrentEnv, TagaVLMDuetAgent, tagavlm_options, view_angles
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS, Action, NavAgent
from tagavlm_plugin.config_utils import ConfigError
from tests.adapters.fake_duet_env import FakeDuetEnv, FrontierAgent, candidates

N_EPISODES = 10


def _run(batch_size: int, strip: bool = False, agent: NavAgent | None = None, **args):
    env = FakeDuetEnv(batch_size=batch_size, n_episodes=N_EPISODES, strip_privileged=strip)
    agent = agent or FrontierAgent()
    duet = TagaVLMDuetAgent(SimpleNamespace(**args), env, agent=agent)
    duet.test(use_dropout=False, feedback="argmax", allow_cheat=False, iters=None)
    return env, duet, {r["instr_id"]: r["trajectory"] for r in duet.get_results()}


def _reference(env: FakeDuetEnv, max_decisions: int = 15) -> dict[str, list[list[str]]]:
    """Each episode alone, stepping the graph directly (no adapter, no sims): the expected paths."""
    out = {}
    for item in env.data:
        agent = FrontierAgent()
        from tagavlm_plugin.agent_api import Episode

        agent.reset(Episode(item["instr_id"], item["scan"], item["path"][0], item["heading"], item["instruction"]))
        here, path = item["path"][0], [[item["path"][0]]]
        g = env.graphs[item["scan"]]
        for _ in range(max_decisions):
            action = agent.act({"viewpoint": here, "candidate": candidates(g, item["scan"], here, 0, None)})
            if action.stop:
                break
            path.append(action.path)
            here = action.path[-1]
        out[item["instr_id"]] = path
    return out


@pytest.mark.parametrize("batch_size", [1, 3, 4])
def test_trajectories_equal_reference_for_any_batch_size(batch_size):
    env, _, got = _run(batch_size)
    assert got == _reference(env)


def test_paths_start_at_start_and_follow_graph_edges():
    env, _, got = _run(4)
    assert set(got) == {item["instr_id"] for item in env.data}
    multi_hop = 0
    for item in env.data:
        traj = got[item["instr_id"]]
        assert traj[0] == [item["path"][0]]
        g = env.graphs[item["scan"]]
        flat = [vp for hop in traj for vp in hop]
        assert all(g.has_edge(a, b) for a, b in zip(flat, flat[1:])), traj
        assert all(len(step) >= 1 for step in traj[1:])
        multi_hop += sum(len(step) > 1 for step in traj[1:])
    assert multi_hop > 0, "the scripted explorer should backtrack at least once"


def test_privileged_keys_are_never_passed_or_needed():
    _, duet, with_keys = _run(4)
    assert not duet.agent.observed_keys & set(PRIVILEGED_KEYS)
    assert {"viewpoint", "candidate", "instruction"} <= duet.agent.observed_keys
    _, _, stripped = _run(4, strip=True)
    assert stripped == with_keys


def test_teleport_faces_the_view_in_which_the_target_was_seen():
    env, _, got = _run(1)
    calls = [c for c in env.env.sims[0].calls if c[0] == "newEpisode"]
    expected = []  # batch 1: the episode's start, then one teleport per move, in data order
    for item in env.data:
        traj = got[item["instr_id"]]
        expected.append((item["scan"], item["path"][0], item["heading"], 0.0))
        for k in range(1, len(traj)):
            hops = traj[k]
            before = hops[-2] if len(hops) > 1 else traj[k - 1][-1]
            cands = {c["viewpointId"]: c for c in candidates(env.graphs[item["scan"]], item["scan"], before, 0, None)}
            expected.append((item["scan"], hops[-1], *view_angles(cands[hops[-1]]["pointId"])))
    assert [c[1:] for c in calls[:len(expected)]] == expected


def test_view_angles_follow_mattersim_convention():
    assert view_angles(12) == (0.0, 0.0)
    h, e = view_angles(35)
    assert math.isclose(h, math.radians(330)) and math.isclose(e, math.radians(30))
    h, e = view_angles(3)
    assert math.isclose(h, math.radians(90)) and math.isclose(e, math.radians(-30))


class _NeverStops(NavAgent):
    name = "never_stops"

    def reset_batch(self, episodes):
        self.n = len(episodes)

    def act_batch(self, observations, indices=None):
        return [Action.move([ob["candidate"][0]["viewpointId"]]) for ob in observations]


def test_budget_from_args_ends_every_episode():
    _, _, got = _run(4, agent=_NeverStops(), max_action_len=3)
    assert all(len(traj) == 1 + 3 for traj in got.values())


class _Teleporter(NavAgent):
    name = "teleporter"

    def reset_batch(self, episodes):
        pass

    def act_batch(self, observations, indices=None):
        return [Action.move(["nowhere"]) for _ in observations]


def test_unobserved_hop_is_refused_with_the_hop_named():
    with pytest.raises(ValueError, match=r"-> nowhere .*not an observed edge"):
        _run(2, agent=_Teleporter())


def test_evaluate_reuses_env_eval_metrics_and_iters_runs_that_many_batches():
    env = FakeDuetEnv(batch_size=4, n_episodes=N_EPISODES)
    duet = TagaVLMDuetAgent(SimpleNamespace(), env, agent=FrontierAgent())
    avg, per_episode = duet.evaluate()
    assert set(avg) == {"nav_error", "sr", "steps"} and len(per_episode["instr_id"]) == N_EPISODES
    env.reset_calls = 0
    duet.test(iters=2)
    assert env.reset_calls == 2 and len(duet.get_results()) == 8
    detailed = duet.get_results(detailed_output=True)
    assert all("details" in r for r in detailed)


def test_missing_tagavlm_config_is_a_clear_error():
    with pytest.raises(ValueError, match="tagavlm_config"):
        TagaVLMDuetAgent(SimpleNamespace(), FakeDuetEnv(batch_size=1, n_episodes=1))


def test_non_greedy_feedback_and_resume_file_are_refused():
    duet = TagaVLMDuetAgent(SimpleNamespace(), FakeDuetEnv(batch_size=1, n_episodes=1), agent=FrontierAgent())
    with pytest.raises(ValueError, match="argmax"):
        duet.test(feedback="sample")
    with pytest.raises(ValueError, match="agent_options.checkpoint"):
        duet.load("snap/best_val_unseen")


BUILTIN_EPISODES = 12


def test_duet_adapter_on_builtin_env_equals_builtin_runner(data_dir):
    """Real connectivity: the adapter driving the built-in env walks exactly what the built-in runner walks."""
    from harness_adapters.builtin.connectivity import Connectivity
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.episodes import load_episodes
    from harness_adapters.builtin.runner import run_episodes

    connectivity = Connectivity(data_dir)
    items = load_episodes(data_dir, "val_unseen")[:BUILTIN_EPISODES]
    runner_env = R2RBatchEnv(data_dir, "val_unseen", batch_size=4, connectivity=connectivity, episodes=items)
    expected = {r.instr_id: r.trajectory for r in run_episodes(runner_env, FrontierAgent(), items)}

    env = R2RBatchEnv(data_dir, "val_unseen", batch_size=4, connectivity=connectivity, episodes=list(items))
    duet = TagaVLMDuetAgent(SimpleNamespace(max_action_len=15), env, agent=FrontierAgent())
    duet.test()
    got = {r["instr_id"]: r["trajectory"] for r in duet.get_results()}
    assert got == expected
    assert sum(len(step) > 1 for traj in got.values() for step in traj[1:]) > 0
    for item in items:
        traj = got[item["instr_id"]]
        assert traj[0][0] == item["path"][0]
        flat = [vp for step in traj for vp in step]
        graph = connectivity.graph(item["scan"])
        assert all(graph.is_edge(a, b) for a, b in zip(flat, flat[1:]))
    avg, _ = duet.evaluate()
    assert {"sr", "spl", "nav_error"} <= set(avg)


def test_privileged_baseline_inside_duet_uses_the_envs_own_shortest_paths_and_metrics():
    """Our oracle baseline run through the adapter on DUET's env objects reaches every goal."""
    env = FakeDuetEnv(batch_size=4, n_episodes=N_EPISODES)
    duet = TagaVLMDuetAgent(SimpleNamespace(), env, agent=ShortestAgent(env.shortest_paths))
    avg, per_episode = duet.evaluate()
    assert avg["sr"] == 100.0 and max(per_episode["nav_error"]) == 0.0
    got = {r["instr_id"]: [vp for step in r["trajectory"] for vp in step] for r in duet.get_results()}
    assert all(got[item["instr_id"]] == item["path"] for item in env.data)


# --- DUET's main_nav: one agent built with the train env, ``agent.env`` swapped per split ---------

SPLITS = {"val_seen": "seen", "val_unseen": "unseen"}
"""Split -> scan prefix of its fake env (no scan shared with the train env or with each other)."""


def _main_nav_valid(args, agent=None, batch_size: int = 3):
    """DUET's ``main_nav.valid`` control flow: the agent built on the train env, then per split
    ``agent.env = env``, ``test(...)``, ``get_results()`` and that env's ``eval_metrics``."""
    train_env = FakeDuetEnv(batch_size=batch_size, n_episodes=N_EPISODES, scan_prefix="train", name="train")
    kwargs = {} if agent is None else {"agent": agent}
    duet = TagaVLMDuetAgent(args, train_env, rank=0, **kwargs)
    out = {}
    for split, prefix in SPLITS.items():
        env = FakeDuetEnv(batch_size=batch_size, n_episodes=N_EPISODES, seed=len(out) + 1, scan_prefix=prefix,
                          name=split)
        duet.env = env
        duet.test(use_dropout=False, feedback="argmax", iters=None)
        preds = duet.get_results()
        out[split] = (env, preds, env.eval_metrics(preds)[0])
    return duet, out


def _alone(env: FakeDuetEnv, agent: NavAgent) -> list[dict]:
    """The same split run by an adapter built directly on its env (no swap): the expected results."""
    fresh = FakeDuetEnv(batch_size=env.batch_size, n_episodes=N_EPISODES, seed=int(env.name == "val_unseen") + 1,
                        scan_prefix=SPLITS[env.name], name=env.name)
    duet = TagaVLMDuetAgent(SimpleNamespace(), fresh, agent=agent)
    duet.test()
    return duet.get_results()


def test_shortest_by_name_reaches_every_goal_on_every_split_after_the_env_swap():
    _, runs = _main_nav_valid(SimpleNamespace(tagavlm_agent="shortest", seed=0))
    for env, preds, summary in runs.values():
        assert summary["sr"] == 100.0 and len(preds) == N_EPISODES
        assert all([vp for step in p["trajectory"] for vp in step] == item["path"] for p, item in zip(preds, env.data))


def test_random_by_name_gives_the_seeded_walks_of_each_split():
    seed = 7
    _, runs = _main_nav_valid(SimpleNamespace(tagavlm_agent="random", tagavlm_set=["max_moves=3"], seed=seed))
    for env, preds, _ in runs.values():
        assert preds == _alone(env, RandomAgent(seed=seed, max_moves=3))
        assert max(len(p["trajectory"]) for p in preds) == 1 + 3
    _, reseeded = _main_nav_valid(SimpleNamespace(tagavlm_agent="random", tagavlm_set=[f"seed={seed + 1}"], seed=seed))
    assert reseeded["val_unseen"][1] == _alone(runs["val_unseen"][0], RandomAgent(seed=seed + 1))
    assert reseeded["val_unseen"][1] != runs["val_unseen"][1]


def test_a_callable_agent_reads_the_current_env_and_a_fixed_one_fails_as_reported():
    _, runs = _main_nav_valid(SimpleNamespace(), agent=lambda env: ShortestAgent(env.shortest_paths))
    assert all(summary["sr"] == 100.0 for _, _, summary in runs.values())
    train_env = FakeDuetEnv(batch_size=1, n_episodes=1, scan_prefix="train", name="train")
    with pytest.raises((KeyError, ValueError), match="seen0|seen1"):
        _main_nav_valid(SimpleNamespace(), agent=ShortestAgent(train_env.shortest_paths))


def test_current_env_view_reads_through_to_the_env_held_now():
    holder = SimpleNamespace(env=FakeDuetEnv(batch_size=1, n_episodes=1, scan_prefix="a", name="a"))
    view = CurrentEnv(holder)
    paths = view.shortest_paths
    assert set(paths) == {"a0", "a1"} and view.name == "a"
    holder.env = FakeDuetEnv(batch_size=1, n_episodes=1, scan_prefix="b", name="b")
    assert set(paths) == {"b0", "b1"} and len(paths) == 2 and view.name == "b"
    with pytest.raises(KeyError, match=r"'a0' is not in env.shortest_paths of the current env \(b\)"):
        paths["a0"]
    assert view.eval_metrics([])[0]["sr"] == 0.0


def _duet_parse_args(argv):
    """DUET's ``r2r/parser.py`` reads its flags with ``parse_known_args``: ours are dropped, not refused."""
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--test", action="store_true")
    args, _ = parser.parse_known_args(argv)
    return args


def test_options_come_from_the_command_line_when_duets_parser_drops_them(monkeypatch):
    argv = ["--test", "--tagavlm_agent", "random", "--batch_size", "2", "--tagavlm_set", "max_moves=2", "seed=5",
            "--tagavlm_config", "x.yaml", "--seed", "1"]
    args = _duet_parse_args(argv)
    assert not hasattr(args, "tagavlm_agent")
    options = tagavlm_options(args, argv)
    assert (options.tagavlm_agent, options.tagavlm_set, options.tagavlm_config) == ("random", ["max_moves=2", "seed=5"],
                                                                                   "x.yaml")
    # a harness parser that declares an option wins over the command line
    declared = SimpleNamespace(tagavlm_agent="stop")
    assert tagavlm_options(declared, argv).tagavlm_agent == "stop"
    assert tagavlm_options(SimpleNamespace(), []).tagavlm_agent == "tagavlm"
    monkeypatch.setattr(sys, "argv", ["r2r/main_nav.py", "--test", "--tagavlm_agent", "shortest"])
    _, runs = _main_nav_valid(_duet_parse_args(sys.argv[1:]))
    assert all(summary["sr"] == 100.0 for _, _, summary in runs.values())


def test_agent_options_from_a_baseline_eval_config(tmp_path):
    config = tmp_path / "random.yaml"
    config.write_text("agent: random\nseed: 0\nagent_options:\n  max_moves: 1\n")
    duet = TagaVLMDuetAgent(SimpleNamespace(tagavlm_agent="random", tagavlm_config=str(config), seed=2),
                            FakeDuetEnv(batch_size=1, n_episodes=1))
    assert isinstance(duet.agent, RandomAgent) and (duet.agent.max_moves, duet.agent.seed) == (1, 2)


def test_unknown_agent_name_or_option_is_a_clear_config_error():
    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    with pytest.raises(ConfigError, match=r"--tagavlm_agent: unknown agent 'gpt' \(available: .*random.*shortest"):
        TagaVLMDuetAgent(SimpleNamespace(tagavlm_agent="gpt"), env)
    with pytest.raises(ConfigError, match="agent_options.foo"):
        TagaVLMDuetAgent(SimpleNamespace(tagavlm_agent="stop", tagavlm_set=["foo=1"]), env)
    with pytest.raises(TypeError, match="NavAgent or a callable"):
        TagaVLMDuetAgent(SimpleNamespace(), env, agent=lambda env: "not an agent")
