"""The DUET-compatible batch env, MatterSim-style sims, the runner and the baseline agents."""
from __future__ import annotations

import math

import pytest

from harness_adapters.builtin.agents import available_agents, build_agent, register_agent
from harness_adapters.builtin.baselines import RandomAgent, ShortestAgent, StopAgent
from harness_adapters.builtin.candidates import CANDIDATE_KEYS
from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.builtin.env import R2RBatchEnv, Sim, snap_elevation
from harness_adapters.builtin.evaluate import EvalConfig
from harness_adapters.builtin.runner import ActionError, run_episodes, strip_privileged
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS, Action, NavAgent
from tagavlm_plugin.config_utils import ConfigError
from tests.adapters.builtin_world import write_world

DEG = math.pi / 180.0
DUET_OBS_KEYS = {"instr_id", "scan", "viewpoint", "viewIndex", "position", "heading", "elevation", "candidate",
                 "navigableLocations", "instruction", "instr_encoding", "gt_path", "distance", "path_id"}


@pytest.fixture()
def world(tmp_path):
    return write_world(tmp_path)


def test_observation_has_duet_keys(world):
    env = R2RBatchEnv(world, "val_tiny", batch_size=3)
    obs = env.reset()
    assert len(obs) == 3 and [o["instr_id"] for o in obs] == ["0_0", "0_1", "0_2"]
    o = obs[0]
    assert set(o) == DUET_OBS_KEYS and o["instr_encoding"] is None  # no _enc.json in the tiny world
    assert o["viewpoint"] == env.batch[0]["path"][0] == env.env.sims[0].getState()[0].location.viewpointId
    assert o["viewIndex"] // 12 == 1 and o["elevation"] == 0.0
    assert o["heading"] == pytest.approx((o["viewIndex"] % 12) * 30 * DEG)
    assert all(tuple(c) == CANDIDATE_KEYS for c in o["candidate"])
    assert o["navigableLocations"][0].viewpointId == o["viewpoint"]
    assert o["distance"] == pytest.approx(env.shortest_distances["grid"][o["viewpoint"]][o["gt_path"][-1]])
    assert env.sims is env.env.sims


def test_duet_wraparound_batching(world):
    env = R2RBatchEnv(world, "val_tiny", batch_size=7)
    ids = [o["instr_id"] for _ in range(9) for o in env.reset()]
    assert len(ids) == 63 and ids[60:] == ["0_0", "0_1", "0_2"]  # the 9th batch wraps to the start


def test_sim_is_mattersim_like(world):
    conn = Connectivity(world)
    sim = Sim(conn)
    with pytest.raises(RuntimeError):
        sim.getState()
    sim.newEpisode(["star"], ["O"], [91 * DEG], [-20 * DEG])
    state = sim.getState()[0]
    assert state.viewIndex == 3
    assert state.heading == pytest.approx(90 * DEG) and state.elevation == pytest.approx(-30 * DEG)
    assert state.navigableLocations[1].viewpointId == "B"
    sim.makeAction([0], [1], [1])  # turn right, look up
    assert sim.getState()[0].viewIndex == 16
    sim.makeAction([0], [-5], [5])  # elevation clamps at the top row
    assert sim.getState()[0].viewIndex == 24 + 11
    sim.makeAction([0], [1], [-1])
    nav = sim.getState()[0].navigableLocations
    sim.makeAction([1], [0], [0])  # walk to the first navigable location
    assert sim.getState()[0].location.viewpointId == nav[1].viewpointId
    with pytest.raises(ValueError, match="out of range"):
        sim.makeAction([99], [0], [0])
    with pytest.raises(ValueError, match="not an included viewpoint"):
        sim.newEpisode(["star"], ["X"], [0.0], [0.0])
    assert [snap_elevation(e * DEG) for e in (-16, -15, 15, 16)] == [0, 1, 1, 2]


def test_shortest_agent_reaches_goal(world):
    env = R2RBatchEnv(world, "val_tiny", batch_size=4)
    results = run_episodes(env, build_agent("shortest", EvalConfig(), env), env.data)
    avg, per = env.eval_metrics([{"instr_id": r.instr_id, "trajectory": r.trajectory} for r in results])
    assert avg["sr"] == 100.0 and avg["spl"] == 100.0 and avg["nav_error"] == 0.0 and avg["nDTW"] == 100.0
    assert len(per["instr_id"]) == 60
    r = results[0]
    assert r.trajectory[0] == [env.data[0]["path"][0]] and [s[0] for s in r.trajectory[1:]] == env.data[0]["path"][1:]
    assert [t[0] for t in r.submission] == env.data[0]["path"] and not r.forced_stop


class Recorder(NavAgent):
    """Moves back and forth between two neighbours forever; records what it is shown."""

    name = "recorder"

    def reset_batch(self, episodes):
        self.episodes = list(episodes)
        self.calls = []

    def act_batch(self, observations, indices=None):
        self.calls.append((len(observations), indices, [set(o) for o in observations]))
        return [Action.move([o["candidate"][0]["viewpointId"]]) for o in observations]


def test_budget_privileged_stripping_and_partial_batches(world):
    env = R2RBatchEnv(world, "val_tiny", batch_size=4)
    agent = Recorder()
    results = run_episodes(env, agent, env.data[:6], max_decisions=3)
    assert all(r.decisions == 3 and r.forced_stop and len(r.trajectory) == 4 for r in results)
    # The last batch holds 2 episodes; nothing privileged ever reaches a non-privileged agent.
    assert agent.calls[-1][0] == 2
    assert all(not (keys & set(PRIVILEGED_KEYS)) for _, _, ks in agent.calls for keys in ks)


def test_indices_for_stopped_episodes(world):
    class StopFirst(Recorder):
        def act_batch(self, observations, indices=None):
            self.calls.append(indices)
            if indices is None:
                moves = [Action.move([o["candidate"][0]["viewpointId"]]) for o in observations[1:]]
                return [Action.stop_here()] + moves
            return [Action.stop_here() for _ in observations]

    env = R2RBatchEnv(world, "val_tiny", batch_size=3)
    agent = StopFirst()
    results = run_episodes(env, agent, env.data[:3])
    assert agent.calls == [None, [1, 2]]
    assert [r.decisions for r in results] == [1, 2, 2]


def test_bad_path_is_refused(world):
    class Teleporter(Recorder):
        def act_batch(self, observations, indices=None):
            return [Action.move(["g33"]) for _ in observations]

    env = R2RBatchEnv(world, "val_tiny", batch_size=1)
    start = next(item for item in env.data if item["path"][0] == "g00")
    with pytest.raises(ActionError, match=rf"episode {start['instr_id']}: .*g00 -> g33 is not an observed edge"):
        run_episodes(env, Teleporter(), [start])


def test_multi_hop_action_walks_every_hop(world):
    plan = {"g00": ["g01"], "g01": ["g02"], "g02": ["g12"], "g12": ["g02", "g01", "g11"]}

    class Backtrack(Recorder):
        def act_batch(self, observations, indices=None):
            return [Action.move(plan[o["viewpoint"]]) if o["viewpoint"] in plan else Action.stop_here()
                    for o in observations]

    env = R2RBatchEnv(world, "val_tiny", batch_size=1)
    item = dict(env.data[0], path=["g00", "g01"], instr_id="x_0")
    (r,) = run_episodes(env, Backtrack(), [item])
    assert r.trajectory == [["g00"], ["g01"], ["g02"], ["g12"], ["g02", "g01", "g11"]]
    assert [t[0] for t in r.submission] == ["g00", "g01", "g02", "g12", "g02", "g01", "g11"]
    assert r.submission[-1][1] == pytest.approx(0.0)  # moved along +y: faces heading 0


def test_a_hop_over_an_unobserved_edge_is_refused(world):
    class Shortcut(Recorder):
        def act_batch(self, observations, indices=None):
            return [Action.move(["g01", "g02"]) for _ in observations]  # g01's edges not yet observed

    env = R2RBatchEnv(world, "val_tiny", batch_size=1)
    item = dict(env.data[0], path=["g00", "g01"], instr_id="x_0")
    with pytest.raises(ActionError, match="episode x_0: hop g01 -> g02 is not an observed edge"):
        run_episodes(env, Shortcut(), [item])


def test_random_agent_is_seeded_and_bounded(world):
    env = R2RBatchEnv(world, "val_tiny", batch_size=5)
    a = run_episodes(env, RandomAgent(seed=3), env.data)
    env2 = R2RBatchEnv(world, "val_tiny", batch_size=2)
    b = run_episodes(env2, RandomAgent(seed=3), env2.data)
    c = run_episodes(env2, RandomAgent(seed=4), env2.data)
    assert [r.trajectory for r in a] == [r.trajectory for r in b]  # batching does not change results
    assert [r.trajectory for r in a] != [r.trajectory for r in c]
    assert all(len(r.trajectory) - 1 == 5 for r in a)
    assert all(len(r.trajectory) == 1 for r in run_episodes(env, StopAgent(), env.data))


def test_agent_registry_and_options(world):
    env = R2RBatchEnv(world, "val_tiny")
    assert {"shortest", "random", "stop"} <= set(available_agents())
    assert isinstance(build_agent("shortest", EvalConfig(), env), ShortestAgent)
    agent = build_agent("random", EvalConfig(seed=7, agent_options={"max_moves": 2}), env)
    assert (agent.seed, agent.max_moves) == (7, 2)
    with pytest.raises(ConfigError, match="unknown config key agent_options.moves"):
        build_agent("random", EvalConfig(agent_options={"moves": 2}), env)
    with pytest.raises(ConfigError, match="agent_options: max_moves must be >= 0"):
        build_agent("random", EvalConfig(agent_options={"max_moves": -1}), env)
    with pytest.raises(ConfigError, match="unknown config key agent_options.x"):
        build_agent("stop", EvalConfig(agent_options={"x": 1}), env)
    with pytest.raises(ConfigError, match="agent: unknown agent 'nope'"):
        build_agent("nope", EvalConfig(), env)
    with pytest.raises(ValueError, match="already registered"):
        register_agent("stop", lambda cfg, env: StopAgent())
    register_agent("lazy_stop_for_test", "harness_adapters.builtin.agents:_stop", overwrite=True)
    assert isinstance(build_agent("lazy_stop_for_test", EvalConfig(), env), StopAgent)
    register_agent("not_an_agent_for_test", lambda cfg, env: object(), overwrite=True)
    with pytest.raises(TypeError, match="not a NavAgent"):
        build_agent("not_an_agent_for_test", EvalConfig(), env)
    with pytest.raises(ValueError, match="module:function"):
        register_agent("bad_lazy_for_test", "no_colon_here")


def test_strip_privileged():
    obs = {"viewpoint": "a", "gt_path": ["a"], "distance": 1.0, "path_id": 3}
    assert strip_privileged(obs) == {"viewpoint": "a"}


def test_shortest_on_real_val_unseen_subset(data_dir):
    env = R2RBatchEnv(data_dir, "val_unseen", batch_size=8)
    items = env.data[:120]
    results = run_episodes(env, build_agent("shortest", EvalConfig(), env), items)
    avg, _ = env.eval_metrics([{"instr_id": r.instr_id, "trajectory": r.trajectory} for r in results])
    assert avg["sr"] == 100.0 and avg["spl"] == 100.0 and avg["oracle_sr"] == 100.0 and avg["nav_error"] == 0.0
    geodesic = sum(env.shortest_distances[i["scan"]][i["path"][0]][i["path"][-1]] for i in items) / len(items)
    assert avg["lengths"] == pytest.approx(geodesic)
