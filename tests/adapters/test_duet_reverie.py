"""The DUET adapter inside DUET's REVERIE code (``reverie/main_nav_obj.py``): a fake of its env
(``fake_duet_env.FakeReverieEnv``) and, with the real data, the built-in harness episode for episode."""
from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from harness_adapters.builtin.baselines import RandomAgent, ShortestAgent
from harness_adapters.duet import TagaVLMDuetAgent
from harness_adapters.harness_agent import TAGAVLM_BOXES_ARG
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS, Action, Episode, NavAgent, as_observation
from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.errors import DataFileError, UserInputError
from tests.adapters.fake_duet_env import (
    FakeReverieEnv,
    LargestObjectFrontier,
    candidates,
    duet_reverie_eval_metrics,
    largest_object,
    obj2vps,
)

N_EPISODES = 12


def _env(tmp_path, **kwargs) -> tuple[FakeReverieEnv, SimpleNamespace]:
    env = FakeReverieEnv(n_episodes=N_EPISODES, **kwargs)
    anno_dir = tmp_path / "annotations"
    anno_dir.mkdir(exist_ok=True)
    env.write_boxes(anno_dir / "BBoxes.json")
    return env, SimpleNamespace(anno_dir=str(anno_dir))  # DUET's reverie/parser.py sets args.anno_dir


def _run(env, args, agent=None):
    duet = TagaVLMDuetAgent(args, env, agent=agent or LargestObjectFrontier())
    duet.test(use_dropout=False, feedback="argmax", allow_cheat=False, iters=None)
    return duet, {r["instr_id"]: r for r in duet.get_results()}


def _reference(env: FakeReverieEnv, max_decisions: int = 15) -> dict[str, tuple[list[list[str]], str | None]]:
    """Each episode alone on the graph (no adapter, no sims, no loop): its path and DUET's ``pred_objid``."""
    out = {}
    for item in env.data:
        agent = LargestObjectFrontier()
        agent.reset(Episode(item["instr_id"], item["scan"], item["path"][0], item["heading"], item["instruction"]))
        here, path = item["path"][0], [[item["path"][0]]]
        g = env.graphs[item["scan"]]
        for _ in range(max_decisions):
            action = agent.act({"viewpoint": here, "candidate": candidates(g, item["scan"], here, 0, None)})
            if action.stop:
                break
            path.append(action.path)
            here = action.path[-1]
        out[item["instr_id"]] = (path, largest_object(env.boxes, item["scan"], here))
    return out


@pytest.mark.parametrize("batch_size", [1, 4, 5])
def test_trajectories_and_pred_objid_equal_the_reference(tmp_path, batch_size):
    env, args = _env(tmp_path, batch_size=batch_size)
    _, got = _run(env, args)
    expected = _reference(env)
    assert {k: (r["trajectory"], r["pred_objid"]) for k, r in got.items()} == expected
    assert {r["pred_objid"] for r in got.values()} - {None}, "some episode should ground an object"


def test_results_have_duets_keys_and_are_json(tmp_path):
    env, args = _env(tmp_path)
    duet, got = _run(env, args)
    assert all(set(r) == {"instr_id", "trajectory", "pred_objid"} for r in got.values())
    assert all(r["pred_objid"] is None or type(r["pred_objid"]) is str for r in got.values())
    json.dumps(duet.get_results(detailed_output=True))  # DUET's --submit json.dumps the results


class _Oracle(NavAgent):
    """Privileged: one hop at a time to the nearest goal viewpoint (``gt_end_vps``), then names the
    target (``gt_obj_id``): what DUET's eval must score SR = RGS = 100."""

    name = "oracle"
    requires_privileged = True
    typed_observations = True
    grounds_objects = True

    def __init__(self, env) -> None:
        self.env = env

    def reset_batch(self, episodes):
        pass

    def act_batch(self, observations, indices=None):
        out = []
        for ob in observations:
            if ob.viewpoint in ob.goal_viewpoints:
                out.append(Action.stop_here())
                continue
            dist = self.env.shortest_distances[ob.scan][ob.viewpoint]
            goal = min(ob.goal_viewpoints, key=lambda vp: dist[vp])
            out.append(Action.move([self.env.shortest_paths[ob.scan][ob.viewpoint][goal][1]]))
        return out

    def ground_batch(self, observations, indices=None):
        return [ob.target_object for ob in observations]


@pytest.mark.parametrize("obj_id_type", [str, int])
def test_an_oracle_scores_sr_and_rgs_100_in_duets_eval(tmp_path, obj_id_type):
    """DUET's ``eval_metrics`` compares ``str(pred_objid) == str(gt_objid)`` (an int from the annotations):
    our string ids ground; the feature file's ids may be ints or strings."""
    env, args = _env(tmp_path, obj_id_type=obj_id_type)
    duet = TagaVLMDuetAgent(args, env, agent=_Oracle(env))
    avg, per_episode = duet.evaluate()
    assert (avg["sr"], avg["rgs"], avg["spl"], avg["rgspl"]) == (100.0, 100.0, 100.0, 100.0)
    assert len(per_episode["instr_id"]) == N_EPISODES
    targets = {item["instr_id"]: str(item["objId"]) for item in env.data}
    assert {r["instr_id"]: r["pred_objid"] for r in duet.get_results()} == targets


def test_duets_test_split_runs_the_baselines(tmp_path):
    """DUET's test items have ``gt_obj_id`` None and ``gt_end_vps`` []: the oracle stops at the start (as on
    R2R's test split) and predicts nothing; random walks and names a visible object. No eval: DUET only
    writes the results (``--submit``), so they must be JSON."""
    env, args = _env(tmp_path, test_split=True)
    oracle = ShortestAgent(env.shortest_paths, env.shortest_distances, oracle_object=True)
    duet, got = _run(env, args, agent=oracle)
    assert {k: (r["trajectory"], r["pred_objid"]) for k, r in got.items()} == \
        {item["instr_id"]: ([item["path"]], None) for item in env.data}
    duet, got = _run(env, args, agent=RandomAgent(seed=0, max_moves=2))
    assert all(len(r["trajectory"]) == 3 for r in got.values())
    assert {r["pred_objid"] for r in got.values()} - {None}
    json.dumps(duet.get_results())


def test_no_prediction_is_none_and_never_grounds(tmp_path):
    """An agent that does not ground (or a stop where nothing is visible): ``pred_objid`` None, RGS 0."""
    env, args = _env(tmp_path)
    from tests.adapters.fake_duet_env import FrontierAgent

    duet = TagaVLMDuetAgent(args, env, agent=FrontierAgent())
    avg, _ = duet.evaluate()
    assert all(r["pred_objid"] is None for r in duet.get_results())
    assert avg["rgs"] == 0.0 and avg["rgspl"] == 0.0


def test_privileged_reverie_keys_are_never_passed_to_an_evaluation_agent(tmp_path):
    env, args = _env(tmp_path)
    duet, with_keys = _run(env, args)
    assert {"obj_ids", "obj_sightings"} <= duet.agent.observed_keys
    assert not duet.agent.observed_keys & set(PRIVILEGED_KEYS)
    stripped_env, _ = _env(tmp_path, strip_privileged=True)
    _, stripped = _run(stripped_env, args)
    assert stripped == with_keys


def test_sightings_are_the_boxes_of_the_listed_objects(tmp_path):
    env, args = _env(tmp_path)
    duet = TagaVLMDuetAgent(args, env, agent=LargestObjectFrontier())
    env.reset()
    for native in env._get_obs():
        ob = duet.with_object_sightings(native)
        assert "obj_sightings" not in native  # DUET's dict is left as it was
        boxes = env.boxes.get(f"{ob['scan']}_{ob['viewpoint']}", {})
        assert ob["obj_sightings"] == {o: [[v, [float(x) for x in b]] for v, b in
                                           zip(boxes[o]["visible_pos"], boxes[o]["bbox2d"])] for o in ob["obj_ids"]}
        typed = as_observation(ob)
        assert [o.obj_id for o in typed.objects] == ob["obj_ids"]


def test_boxes_from_the_command_line_win_over_anno_dir(tmp_path, monkeypatch):
    env, args = _env(tmp_path)
    elsewhere = tmp_path / "mine.json"
    env.write_boxes(elsewhere)
    monkeypatch.setattr("sys.argv", ["reverie/main_nav_obj.py", "--test", f"--{TAGAVLM_BOXES_ARG}", str(elsewhere)])
    duet = TagaVLMDuetAgent(SimpleNamespace(anno_dir=str(tmp_path / "nowhere")), env, agent=LargestObjectFrontier())
    assert duet.boxes_file() == elsewhere
    duet.test()
    _, expected = _run(env, args)
    assert {r["instr_id"]: r for r in duet.get_results()} == expected


def test_missing_boxes_are_one_line_errors_naming_the_file(tmp_path):
    env, _ = _env(tmp_path)
    missing = tmp_path / "no_such_dir"
    duet = TagaVLMDuetAgent(SimpleNamespace(anno_dir=str(missing)), env, agent=LargestObjectFrontier())
    with pytest.raises(ConfigError, match=rf"boxes not found: {missing}/BBoxes.json \(from args.anno_dir"):
        duet.test()
    duet = TagaVLMDuetAgent(SimpleNamespace(tagavlm_boxes=str(missing / "b.json")), env, agent=LargestObjectFrontier())
    with pytest.raises(ConfigError, match=r"not found: .*b.json \(from --tagavlm_boxes\)") as info:
        duet.test()
    assert "\n" not in str(info.value) and isinstance(info.value, UserInputError)
    duet = TagaVLMDuetAgent(SimpleNamespace(), env, agent=LargestObjectFrontier())
    with pytest.raises(ConfigError, match="no args.anno_dir .* pass --tagavlm_boxes"):
        duet.test()


def test_an_object_the_boxes_do_not_show_there_is_named(tmp_path):
    env, args = _env(tmp_path)
    boxes = dict(env.boxes)
    key = next(k for k, v in boxes.items() if any(info["visible_pos"] for info in v.values()))
    obj_id = next(o for o, info in boxes[key].items() if info["visible_pos"])
    boxes[key] = {o: info for o, info in boxes[key].items() if o != obj_id}
    (tmp_path / "annotations" / "BBoxes.json").write_text(json.dumps(boxes))
    scan, vp = key.split("_")
    start = {"scan": scan, "viewpoint": vp, "instr_id": "x_0", "obj_ids": [int(obj_id)]}
    duet = TagaVLMDuetAgent(args, env, agent=LargestObjectFrontier())
    with pytest.raises(DataFileError, match=rf"BBoxes.json: object {obj_id} of observation x_0 \(scan {scan}, "
                                            rf"viewpoint {vp}\) is not visible there"):
        duet.with_object_sightings(start)


def test_a_bad_boxes_file_is_named(tmp_path):
    env, args = _env(tmp_path)
    (tmp_path / "annotations" / "BBoxes.json").write_text('{"a_b": {"7": {"name": "x", "visible_pos": [3], '
                                                           '"bbox2d": [[600, 0, 100, 10]]}}}')
    duet = TagaVLMDuetAgent(args, env, agent=LargestObjectFrontier())
    with pytest.raises(ValueError, match=r"BBoxes.json: a_b, object .7.: .bbox2d.\[0\]: box .* outside the 640 x 480"):
        duet.test()


def test_r2r_results_stay_without_pred_objid(tmp_path):
    """An env without ``obj_ids`` (R2R, R4R) needs no boxes and its results keep R2R's keys."""
    from tests.adapters.fake_duet_env import FakeDuetEnv

    duet = TagaVLMDuetAgent(SimpleNamespace(), FakeDuetEnv(batch_size=3, n_episodes=5), agent=LargestObjectFrontier())
    duet.test()
    assert all(set(r) == {"instr_id", "trajectory"} for r in duet.get_results())


# --- real data: DUET's REVERIE observation dicts over the built-in env vs the built-in runner ------

BUILTIN_EPISODES = 24


@pytest.fixture(scope="module")
def reverie_val_seen(data_dir):
    from harness_adapters.builtin.connectivity import Connectivity
    from harness_adapters.datasets import get_dataset

    if not (data_dir / "reverie" / "BBoxes.json").is_file():
        pytest.skip(f"REVERIE data not found under {data_dir / 'reverie'} (TAGAVLM_DATA_DIR)")
    dataset = get_dataset("reverie")
    connectivity = Connectivity(data_dir)
    items = dataset.load(data_dir, "val_seen", connectivity)
    # every 50th instruction: many scans, goals near and far
    return dataset, connectivity, dataset.object_boxes(data_dir), items[::50][:BUILTIN_EPISODES]


def _duet_shaped_env(data_dir, connectivity, boxes, items, batch_size):
    """The built-in env behind DUET's REVERIE observation keys, written here from DUET's ``_get_obs``:
    ``obj_ids`` (ints, no sightings), ``gt_obj_id`` (the annotation's int), ``gt_end_vps``, and
    ``distance`` to the nearest goal viewpoint."""
    from harness_adapters.builtin.env import R2RBatchEnv

    class DuetReverieEnv(R2RBatchEnv):
        def observation(self, i):
            ob = super().observation(i)
            item = self.batch[i]
            ob["obj_ids"] = [int(o) for o in boxes.visible(ob["scan"], ob["viewpoint"])]
            ob["gt_end_vps"] = list(item["goal_viewpoints"])
            ob["gt_obj_id"] = int(item["obj_id"])
            dist = self.shortest_distances[ob["scan"]][ob["viewpoint"]]
            ob["distance"] = min(dist[vp] for vp in item["goal_viewpoints"])
            return ob

    return DuetReverieEnv(data_dir, "val_seen", batch_size=batch_size, connectivity=connectivity,
                          episodes=list(items))


AGENTS = {
    "frontier": lambda env: LargestObjectFrontier(),
    "shortest_oracle_object": lambda env: ShortestAgent(env.shortest_paths, env.shortest_distances, oracle_object=True),
    "random": lambda env: RandomAgent(seed=0),
}


@pytest.mark.parametrize("agent_name", sorted(AGENTS))
def test_adapter_on_duet_shaped_reverie_equals_builtin_runner(data_dir, reverie_val_seen, agent_name):
    """Episode for episode the same trajectory and object, and DUET's eval (a replica) on the adapter's
    results gives the REVERIE dataset module's numbers on the runner's records."""
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.runner import run_episodes

    dataset, connectivity, boxes, items = reverie_val_seen
    runner_env = R2RBatchEnv(data_dir, "val_seen", batch_size=4, connectivity=connectivity, episodes=list(items),
                             object_boxes=boxes)
    results = run_episodes(runner_env, AGENTS[agent_name](runner_env), items)
    expected = {r.instr_id: (r.trajectory, r.pred_obj_id) for r in results}

    env = _duet_shaped_env(data_dir, connectivity, boxes, items, batch_size=4)
    args = SimpleNamespace(max_action_len=15, anno_dir=str(data_dir / "reverie"))
    duet = TagaVLMDuetAgent(args, env, agent=AGENTS[agent_name](env))
    duet.test()
    got = {r["instr_id"]: (r["trajectory"], r["pred_objid"]) for r in duet.get_results()}
    assert got == expected

    records = []
    for item, result in zip(items, results):
        record = result.to_json()
        record.update(dataset.score(runner_env, item, record))
        records.append(record)
    gt_trajs = {item["instr_id"]: (item["scan"], item["path"], int(item["obj_id"])) for item in items}
    vps = obj2vps(json.loads((data_dir / "reverie" / "BBoxes.json").read_text()))
    duet_avg, _ = duet_reverie_eval_metrics(duet.get_results(), gt_trajs, vps, env.shortest_distances)
    ours = dataset.aggregate(records)
    assert duet_avg == pytest.approx(ours)
    if agent_name == "shortest_oracle_object":
        assert (duet_avg["sr"], duet_avg["rgs"]) == (100.0, 100.0)
    else:
        assert sum(p is not None for _, p in got.values()) > 0 and duet_avg["sr"] < 100
