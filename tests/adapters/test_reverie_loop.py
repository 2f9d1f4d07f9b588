"""REVERIE in the one episode loop: the grounding step's contract (``loop.run_batch``), the objects of
typed observations (``observations.from_duet``), the built-in env's REVERIE observations, the
baselines' predictions and their scores on the real val_unseen split and on the synthetic split."""
from __future__ import annotations

import json
import math
import random

import pytest

from harness_adapters.builtin.agents import build_agent
from harness_adapters.builtin.baselines import RandomAgent, ShortestAgent, StopAgent
from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.builtin.env import R2RBatchEnv
from harness_adapters.builtin.evaluate import EvalConfig
from harness_adapters.builtin.runner import run_episodes
from harness_adapters.datasets import get_dataset
from harness_adapters.datasets import reverie as rv
from harness_adapters.loop import ActionError, Harness, run_batch
from harness_adapters.observations import from_duet
from tagavlm_plugin.agent_api import Action, CandidateView, Episode, NavAgent, ObjectView, Observation
from tagavlm_plugin.config_utils import ConfigError
from tests.conftest import DATA_ENV

R2R_RECORD_KEYS = {"instr_id", "scan", "trajectory", "submission", "decisions", "forced_stop"}

# ----------------------------------------------------------------------------- the contract, on a line
LINE = {"a": ["b"], "b": ["a", "c"], "c": ["b", "d"], "d": ["c"]}
POSITIONS = {vp: (float(k), 0.0, 0.0) for k, vp in enumerate(LINE)}
SEEN = {"a": (), "b": ("1",), "c": ("2", "3"), "d": ("3",)}
"""Objects visible from each viewpoint of the line (none from a); the target is 3."""


class ObjectLine(Harness):
    """Episodes on the line a-b-c-d with objects (``objects=None`` everywhere when ``with_objects`` is off);
    counts how often the harness is observed."""

    def __init__(self, starts, with_objects=True):
        self.starts, self.with_objects = list(starts), with_objects
        self.observed: list[list[int]] = []

    def start(self):
        self.at = list(self.starts)
        episodes = [Episode(f"e{i}", "line", s, 0.0, "find the vase") for i, s in enumerate(self.starts)]
        return episodes, [self._native(i) for i in range(len(self.starts))]

    def _native(self, i):
        here = self.at[i]
        objects = tuple(ObjectView(o, ((0, (1.0, 1.0, 10.0, 10.0)),)) for o in SEEN[here])
        return Observation(viewpoint=here, position=POSITIONS[here], instr_id=f"e{i}", scan="line",
                           candidates=tuple(CandidateView(n, POSITIONS[n], 0) for n in LINE[here]),
                           objects=objects if self.with_objects else None, target_object="3",
                           goal_viewpoints=("c", "d"))

    def observe(self, active):
        self.observed.append(list(active))
        return [self._native(i) for i in active]

    def move(self, i, ob, action, record):
        self.at[i] = action.path[-1]

    def to_observation(self, ob, privileged):
        return ob if privileged else Observation(**{**ob.__dict__, "target_object": None, "goal_viewpoints": None})


class Grounder(NavAgent):
    """Walks ``plan`` (viewpoint -> next hop; stop elsewhere), names ``answer(observation)`` at the end."""

    name = "grounder"
    typed_observations = True
    grounds_objects = True

    def __init__(self, plan, answer=lambda ob: ob.objects[-1].obj_id):
        self.plan, self.answer, self.calls = plan, answer, []

    def reset_batch(self, episodes):
        pass

    def act_batch(self, observations, indices=None):
        return [Action.move([self.plan[o.viewpoint]]) if o.viewpoint in self.plan else Action.stop_here()
                for o in observations]

    def ground_batch(self, observations, indices=None):
        self.calls.append((indices, [o.viewpoint for o in observations]))
        return [self.answer(o) for o in observations]


def test_grounding_once_per_ended_episode_grouped_by_decision():
    agent = Grounder({"a": "b", "b": "c"})
    harness = ObjectLine(["a", "c", "b", "c"])
    records = run_batch(harness, agent, max_decisions=5)
    # e1, e3 stop at once (c), e2 at decision 1 (c), e0 at decision 2 (c): one call per decision round
    assert agent.calls == [([1, 3], ["c", "c"]), ([2], ["c"]), ([0], ["c"])]
    assert [r.pred_obj_id for r in records] == ["3"] * 4
    assert harness.observed == [[0, 2], [0]]  # no observation beyond the decisions


def test_a_whole_batch_ending_together_is_grounded_in_one_call_without_indices():
    agent = Grounder({})
    records = run_batch(ObjectLine(["b", "c"]), agent)
    assert agent.calls == [(None, ["b", "c"])] and [r.pred_obj_id for r in records] == ["1", "3"]


def test_a_forced_stop_is_observed_again_at_its_final_viewpoint():
    agent = Grounder({"a": "b", "b": "c", "c": "d"})
    harness = ObjectLine(["a", "c"])
    records = run_batch(harness, agent, max_decisions=2)
    # e1 walks c -> d and stops at d (decision 1); e0 is moved to c by its last decision: observed again
    assert [r.forced_stop for r in records] == [True, False]
    assert harness.observed == [[0, 1], [0]]
    assert agent.calls == [(None, ["c", "d"])]  # both ended at the last decision: one call
    assert [r.trajectory[-1] for r in records] == [["c"], ["d"]]


def test_an_empty_object_list_gives_no_prediction_without_asking():
    agent = Grounder({})
    records = run_batch(ObjectLine(["a", "b"]), agent)
    assert agent.calls == [([1], ["b"])] and [r.pred_obj_id for r in records] == [None, "1"]


def test_an_id_that_is_not_visible_is_refused():
    with pytest.raises(ActionError, match=r"agent 'grounder', episode e0: object '7' is not one of the objects "
                                          r"visible from c \(2, 3\)"):
        run_batch(ObjectLine(["c"]), Grounder({}, answer=lambda ob: "7"))
    with pytest.raises(ActionError, match="episode e0: object 3 is not one"):  # ids are strings
        run_batch(ObjectLine(["c"]), Grounder({}, answer=lambda ob: 3))

    class Short(Grounder):
        def ground_batch(self, observations, indices=None):
            return []

    with pytest.raises(ActionError, match="returned 0 object ids for 1 observations"):
        run_batch(ObjectLine(["c"]), Short({}))


def test_no_grounding_means_no_call_and_no_extra_observation():
    plan = {"a": "b", "b": "c", "c": "d"}
    for harness, agent in [(ObjectLine(["a", "c"]), RandomAgent(seed=0, max_moves=9)),  # grounds, no objects:
                           (ObjectLine(["a", "c"], with_objects=False), Grounder(plan))]:
        if isinstance(agent, RandomAgent):
            agent.grounds_objects = False  # a non-grounding agent on a task with objects
        records = run_batch(harness, agent, max_decisions=2)
        assert harness.observed == [[0, 1]]  # only the second decision's observation
        assert all(r.pred_obj_id is None for r in records)
        assert getattr(agent, "calls", []) == []


def test_privileged_fields_reach_only_privileged_agents():
    shown = []

    class Peek(Grounder):
        def ground_batch(self, observations, indices=None):
            shown.extend(observations)
            return super().ground_batch(observations, indices)

    run_batch(ObjectLine(["c"]), Peek({}))
    assert shown[0].target_object is None and shown[0].goal_viewpoints is None and shown[0].objects
    oracle = ShortestAgent({"line": {"c": {"c": ["c"]}}}, {"line": {"c": {"c": 0.0, "d": 2.0}}}, oracle_object=True)
    (record,) = run_batch(ObjectLine(["c"]), oracle)
    assert record.pred_obj_id == "3"


# ----------------------------------------------------------------------------- typed observations
def test_from_duet_objects_and_privileged_keys():
    ob = {"instr_id": "5_7_0", "viewpoint": "v", "obj_ids": ["7", "8"], "obj_sightings": {"7": [[3, [1, 2, 30, 40]]]},
          "gt_obj_id": 7, "gt_end_vps": ["v", "w"]}
    typed = from_duet(ob, privileged=True)
    assert typed.objects == (ObjectView("7", ((3, (1.0, 2.0, 30.0, 40.0)),)), ObjectView("8", ()))
    assert typed.target_object == "7" and typed.goal_viewpoints == ("v", "w")
    plain = from_duet(ob)
    assert plain.objects == typed.objects and plain.target_object is None and plain.goal_viewpoints is None
    assert from_duet({"viewpoint": "v"}).objects is None
    assert from_duet({"viewpoint": "v", "obj_ids": []}).objects == ()


@pytest.mark.parametrize("extra, error, message", [
    ({"obj_ids": "78"}, ValueError, "observation 5_7_0: obj_ids must be a list of object ids"),
    ({"obj_ids": [None]}, ValueError, r"observation 5_7_0: obj_ids\[0\] must hold object ids"),
    ({"obj_ids": ["7"], "obj_sightings": {"8": []}}, KeyError, "obj_sightings names objects not in obj_ids: 8"),
    ({"obj_ids": ["7"], "obj_sightings": [1]}, ValueError, "obj_sightings must map object ids to sightings"),
    ({"obj_ids": ["7"], "obj_sightings": {"7": [[3, [1, 2]]]}}, ValueError,
     r"obj_sightings\['7'\]\[0\] must be \[view_index, \[x, y, w, h\]\]"),
    ({"obj_ids": ["7"], "obj_sightings": {"7": 3}}, ValueError, r"obj_sightings\['7'\] must be a list"),
])
def test_from_duet_refuses_bad_object_keys_naming_observation_and_key(extra, error, message):
    with pytest.raises(error, match=message):
        from_duet({"instr_id": "5_7_0", "viewpoint": "v", **extra})


# ----------------------------------------------------------------------------- baselines, unit
def test_shortest_picks_the_nearest_goal_once_ties_in_order():
    d = {"s": {"s": 0.0, "x": 1.0, "p": 2.0, "q": 2.0, "r": 5.0}, "x": {"x": 0.0, "r": 1.0, "p": 3.0, "q": 3.0}}
    paths = {"s": {"p": ["s", "x", "p"], "q": ["s", "x", "q"]}, "x": {"p": ["x", "p"], "q": ["x", "q"]}}
    agent = ShortestAgent({"m": paths}, {"m": d})
    agent.reset_batch([Episode("e", "m", "s", 0.0, "")])

    def ob(vp):
        return Observation(vp, scan="m", instr_id="e", goal_viewpoints=("r", "q", "p", "off_graph"))

    assert agent.act_batch([ob("s")])[0].path == ["x"]  # q and p tie at 2 m: q comes first; r is farther
    assert agent.act_batch([ob("x")])[0].path == ["q"]  # kept, although r is nearer from x
    assert not agent.grounds_objects
    with pytest.raises(ValueError, match="no goal viewpoint .* is reachable from s"):
        agent.reset_batch([Episode("e", "m", "s", 0.0, "")])
        agent.act_batch([Observation("s", scan="m", instr_id="e", goal_viewpoints=("off_graph",))])


def test_registry_options_of_the_baselines(tmp_path):
    from tests.adapters.builtin_world import write_world

    env = R2RBatchEnv(write_world(tmp_path), "val_tiny")
    oracle = build_agent("shortest", EvalConfig(agent_options={"oracle_object": True}), env)
    assert oracle.grounds_objects and oracle.oracle_object
    assert not build_agent("shortest", EvalConfig(), env).grounds_objects
    with pytest.raises(ConfigError, match="unknown config key agent_options.oracle"):
        build_agent("shortest", EvalConfig(agent_options={"oracle": True}), env)
    with pytest.raises(ConfigError, match="agent_options.oracle_object: expected true/false"):
        build_agent("shortest", EvalConfig(agent_options={"oracle_object": "yes"}), env)
    with pytest.raises(ConfigError, match="unknown config key agent_options.oracle_object"):
        build_agent("stop", EvalConfig(agent_options={"oracle_object": True}), env)
    assert build_agent("random", EvalConfig(), env).grounds_objects
    assert not StopAgent.grounds_objects


# ----------------------------------------------------------------------------- the built-in env, real REVERIE
@pytest.fixture(scope="module")
def reverie(data_dir):
    root = data_dir / rv.REVERIE_DIRNAME
    if not (root / rv.BBOXES_FILE).is_file() or not (root / "REVERIE_val_unseen.json").is_file():
        pytest.skip(f"REVERIE data not found under {root}; set {DATA_ENV} to a folder with reverie/ "
                    f"(BBoxes.json, REVERIE_val_unseen.json)")
    dataset = get_dataset("reverie")
    connectivity = Connectivity(data_dir)
    episodes = dataset.load(data_dir, "val_unseen", connectivity)
    boxes = dataset.object_boxes(data_dir)
    raw = json.loads((root / rv.BBOXES_FILE).read_text(encoding="utf-8"))
    return dataset, connectivity, episodes, boxes, raw


def _env(data_dir, reverie, batch_size=8, episodes=None):
    _, connectivity, all_episodes, boxes, _ = reverie
    return R2RBatchEnv(data_dir, "val_unseen", batch_size=batch_size, connectivity=connectivity,
                       episodes=all_episodes if episodes is None else episodes, object_boxes=boxes)


def test_env_observations_equal_the_boxes_file(data_dir, reverie):
    _, _, episodes, _, raw = reverie
    env = _env(data_dir, reverie, batch_size=1)
    rng = random.Random(0)
    checked = 0
    for item in rng.sample(episodes, 60):
        (ob,) = env.reset([item])
        for vp in [item["path"][0], *item["goal_viewpoints"][:2]]:
            if vp not in env.connectivity.graph(item["scan"]):
                continue
            env.teleport(0, vp, 12)
            ob = env.observation(0)
            entry = raw.get(f"{item['scan']}_{vp}", {})
            visible = [o for o, info in entry.items() if info["visible_pos"]]
            assert ob["obj_ids"] == visible
            assert ob["obj_sightings"] == {o: [list(p) for p in zip(entry[o]["visible_pos"], entry[o]["bbox2d"])]
                                           for o in visible}
            assert ob["gt_obj_id"] == item["obj_id"] and ob["gt_end_vps"] == item["goal_viewpoints"]
            graph = env.connectivity.graph(item["scan"])
            assert ob["distance"] == min(graph.distance(vp, g) for g in item["goal_viewpoints"] if g in graph)
            if vp in item["goal_viewpoints"]:
                assert ob["distance"] == 0.0 and item["obj_id"] in ob["obj_ids"]
            checked += 1
    assert checked > 100


def test_env_without_boxes_keeps_r2r_observations(data_dir, reverie):
    _, connectivity, episodes, _, _ = reverie
    env = R2RBatchEnv(data_dir, "val_unseen", connectivity=connectivity, episodes=episodes[:1])
    (ob,) = env.reset()
    assert not {"obj_ids", "obj_sightings", "gt_obj_id", "gt_end_vps"} & set(ob)
    assert ob["distance"] == env.connectivity.graph(ob["scan"]).distance(ob["viewpoint"], episodes[0]["path"][-1])


def test_privileged_keys_are_filtered_for_non_privileged_agents(data_dir, reverie):
    _, _, episodes, _, _ = reverie
    env = _env(data_dir, reverie, batch_size=2)
    seen = []

    class Native(NavAgent):  # reads the env's dicts
        name = "native"

        def reset_batch(self, episodes):
            pass

        def act_batch(self, observations, indices=None):
            seen.extend(observations)
            return [Action.stop_here() for _ in observations]

    class Typed(Native):
        typed_observations = True

    run_episodes(env, Native(), episodes[:2])
    run_episodes(env, Typed(), episodes[:2])
    native, typed = seen[:2], seen[2:]
    assert all("obj_ids" in ob and "obj_sightings" in ob for ob in native)
    assert not any({"gt_obj_id", "gt_end_vps", "distance", "gt_path"} & set(ob) for ob in native)
    assert all(ob.objects is not None and ob.target_object is None and ob.goal_viewpoints is None
               and ob.goal_distance is None for ob in typed)


def _score(dataset, env, items, results):
    records = []
    for item, result in zip(items, results):
        record = result.to_json()
        assert set(record) == R2R_RECORD_KEYS | {"pred_obj_id"}
        record.update(dataset.score(env, item, record))
        records.append(record)
    return dataset.aggregate(records), records


def test_baselines_on_the_whole_of_val_unseen(data_dir, reverie):
    """All 3,521 instructions of val_unseen (seconds on one core)."""
    dataset, _, episodes, _, _ = reverie
    assert len(episodes) == 3521
    env = _env(data_dir, reverie)
    summaries = {}
    for name, options in [("shortest", {"oracle_object": True}), ("shortest", {}), ("random", {}), ("stop", {})]:
        agent = build_agent(name, EvalConfig(agent_options=options), env)
        summary, records = _score(dataset, env, episodes, run_episodes(env, agent, episodes))
        summaries[name + ("_oracle" if options else "")] = summary
        for item, record in zip(episodes, records):
            visible = env.object_boxes.visible(item["scan"], record["trajectory"][-1][-1])
            assert record["pred_obj_id"] is None or record["pred_obj_id"] in visible
    oracle, blind, rand, stop = (summaries[k] for k in ("shortest_oracle", "shortest", "random", "stop"))
    assert oracle["sr"] == oracle["oracle_sr"] == oracle["rgs"] == oracle["spl"] == oracle["rgspl"] == 100.0
    assert blind["sr"] == 100.0 and blind["rgs"] == 0.0
    assert 0.0 < rand["sr"] < 20.0 and 0.0 < rand["rgs"] < rand["sr"]
    assert stop["rgs"] == 0.0 and stop["lengths"] == 0.0
    print({k: {m: round(v, 2) for m, v in s.items()} for k, s in summaries.items()})


def test_random_grounding_does_not_depend_on_batching(data_dir, reverie):
    _, _, episodes, _, _ = reverie
    items = episodes[:40]
    one = run_episodes(_env(data_dir, reverie, batch_size=1, episodes=items), RandomAgent(seed=5), items)
    many = run_episodes(_env(data_dir, reverie, batch_size=7, episodes=items), RandomAgent(seed=5), items)
    assert [r.to_json() for r in one] == [r.to_json() for r in many]
    assert sum(r.pred_obj_id is not None for r in one) > 10
    # the walk is the R2R walk: grounding draws from its own generator
    r2r_env = R2RBatchEnv(data_dir, "val_unseen", batch_size=7, connectivity=_env(data_dir, reverie).connectivity,
                          episodes=items)
    plain = run_episodes(r2r_env, RandomAgent(seed=5), items)
    assert [r.trajectory for r in plain] == [r.trajectory for r in one]


class CountingEnv(R2RBatchEnv):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = 0

    def observation(self, i):
        self.calls += 1
        return super().observation(i)


def test_r2r_records_and_observations_are_unchanged(data_dir):
    """On R2R (no boxes) a grounding agent adds no key and no observation: one per decision."""
    env = CountingEnv(data_dir, "val_unseen", batch_size=4)
    items = env.data[:12]
    for agent in (RandomAgent(seed=1, max_moves=20), ShortestAgent(env.shortest_paths), StopAgent()):
        env.calls = 0
        results = run_episodes(env, agent, items, max_decisions=3)
        assert all(set(r.to_json()) == R2R_RECORD_KEYS for r in results)
        assert env.calls == sum(r.decisions for r in results)
    assert any(r.forced_stop for r in run_episodes(env, RandomAgent(seed=1, max_moves=20), items, max_decisions=3))


def test_forced_stops_on_reverie_are_observed_once_more(data_dir, reverie):
    _, _, episodes, _, _ = reverie
    items = episodes[:12]
    env = CountingEnv(data_dir, "val_unseen", batch_size=4, connectivity=reverie[1], episodes=items,
                      object_boxes=reverie[3])
    results = run_episodes(env, RandomAgent(seed=1, max_moves=20), items, max_decisions=3)
    forced = sum(r.forced_stop for r in results)
    assert forced == len(items)  # the walk outlasts the budget
    assert env.calls == sum(r.decisions for r in results) + forced
    env.calls = 0
    results = run_episodes(env, ShortestAgent(env.shortest_paths, env.shortest_distances), items, max_decisions=3)
    assert env.calls == sum(r.decisions for r in results)  # no oracle: nothing grounded, nothing re-observed
    assert all(r.to_json()["pred_obj_id"] is None for r in results)


# ----------------------------------------------------------------------------- the synthetic REVERIE split
def test_the_synthetic_reverie_split_runs_through_the_loop(tmp_path):
    from harness_adapters.synthetic import RenderConfig, WorldConfig, generate_world
    from harness_adapters.synthetic.objects import generate_reverie

    cfg = WorldConfig(seed=4, seen_houses=1, unseen_houses=1, train_paths_per_house=2, val_paths_per_house=3,
                      render=RenderConfig(view_width=32, view_height=24, skybox_face=24))
    info = generate_world(tmp_path, cfg)
    counts = generate_reverie(tmp_path, cfg)
    dataset = get_dataset("reverie")
    split = max(counts, key=counts.get)
    connectivity = Connectivity(info.root)
    episodes = dataset.load(info.root, split, connectivity)
    boxes = dataset.object_boxes(info.root)
    env = R2RBatchEnv(info.root, split, batch_size=3, connectivity=connectivity, episodes=episodes,
                      object_boxes=boxes)
    oracle, _ = _score(dataset, env, episodes, run_episodes(env, ShortestAgent(
        env.shortest_paths, env.shortest_distances, oracle_object=True), episodes))
    assert oracle["sr"] == oracle["rgs"] == 100.0
    results = run_episodes(env, RandomAgent(seed=0), episodes)
    summary, records = _score(dataset, env, episodes, results)
    for item, record in zip(episodes, records):
        visible = boxes.visible(item["scan"], record["trajectory"][-1][-1])
        assert (record["pred_obj_id"] in visible) if visible else record["pred_obj_id"] is None
    assert math.isfinite(summary["rgs"])
