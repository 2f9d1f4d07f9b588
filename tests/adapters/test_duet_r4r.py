"""The DUET adapter on R4R (``r2r/main_nav.py --dataset r4r``): DUET runs R4R through the same
``R2RNavBatch`` as R2R, with ``R4R_{split}_enc.json`` and ``instr_id = '{path_id}_{j}'``; nothing in
the adapter differs. On the real data (R4R val_seen made here by the published procedure), the
adapter's episodes equal the built-in runner's and DUET's eval of them equals the R4R dataset module's."""
from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from harness_adapters.builtin.baselines import RandomAgent, ShortestAgent
from harness_adapters.duet import TagaVLMDuetAgent
from tests.adapters.fake_duet_env import FrontierAgent

EVERY = 23
"""Every 23rd of val_seen's 1,035 instructions: 45 episodes over many scans and joins."""
DUET_R4R_BUDGET = 15
"""``--max_action_len`` of DUET's ``scripts/run_r4r.sh`` (the same as R2R's)."""


@pytest.fixture(scope="module")
def r4r_val_seen(data_dir, tmp_path_factory):
    from harness_adapters.builtin.connectivity import Connectivity
    from harness_adapters.datasets import get_dataset
    from harness_adapters.datasets.r4r import make_r4r

    root = tmp_path_factory.mktemp("r4r_data")
    (root / "connectivity").symlink_to(data_dir / "connectivity")
    (root / "r4r").mkdir()
    raw = make_r4r(data_dir, "val_seen")
    (root / "r4r" / "R4R_val_seen.json").write_text(json.dumps(raw))
    connectivity = Connectivity(root)
    dataset = get_dataset("r4r")
    items = dataset.load(root, "val_seen", connectivity)
    return dataset, connectivity, raw, items


def test_instruction_ids_are_duets(r4r_val_seen):
    """DUET's ``r2r/data_utils.construct_instrs``: one episode per instruction, ``'%s_%d' % (path_id, j)``."""
    _, _, raw, items = r4r_val_seen
    assert [item["instr_id"] for item in items] == [f"{x['path_id']}_{j}" for x in raw
                                                    for j in range(len(x["instructions"]))]
    assert len(items) == 1035


AGENTS = {
    "frontier": lambda env: FrontierAgent(),
    "shortest": lambda env: ShortestAgent(env.shortest_paths, env.shortest_distances),
    "random": lambda env: RandomAgent(seed=0),
}


@pytest.mark.parametrize("agent_name", sorted(AGENTS))
def test_adapter_on_r4r_equals_builtin_runner(r4r_val_seen, agent_name):
    from harness_adapters.builtin.env import R2RBatchEnv
    from harness_adapters.builtin.runner import run_episodes

    dataset, connectivity, _, items = r4r_val_seen
    items = items[::EVERY]
    data_dir = connectivity.data_dir
    runner_env = R2RBatchEnv(data_dir, "val_seen", batch_size=4, connectivity=connectivity, episodes=list(items))
    results = run_episodes(runner_env, AGENTS[agent_name](runner_env), items, max_decisions=DUET_R4R_BUDGET)
    expected = {r.instr_id: r.trajectory for r in results}

    env = R2RBatchEnv(data_dir, "val_seen", batch_size=4, connectivity=connectivity, episodes=list(items))
    duet = TagaVLMDuetAgent(SimpleNamespace(max_action_len=DUET_R4R_BUDGET), env, agent=AGENTS[agent_name](env))
    duet.test()
    preds = duet.get_results()
    assert {r["instr_id"]: r["trajectory"] for r in preds} == expected
    assert all(set(r) == {"instr_id", "trajectory"} for r in preds)  # R2R's result keys: no pred_objid

    records = []
    for item, result in zip(items, results):
        record = result.to_json()
        record.update(dataset.score(runner_env, item, record))
        records.append(record)
    ours = dataset.aggregate(records)
    duet_avg, _ = env.eval_metrics(preds)  # the env's eval is DUET's r2r/env.py eval_metrics (R4R included)
    assert duet_avg == pytest.approx({k: ours[k] for k in duet_avg})
    assert {"nDTW", "SDTW", "CLS"} <= set(duet_avg)
    if agent_name == "shortest":
        assert duet_avg["sr"] == 100.0 and duet_avg["nDTW"] < 100.0  # R4R's reference paths are not shortest
