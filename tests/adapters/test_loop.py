"""The one episode loop (``harness_adapters.loop``) driven by a harness that is not DUET-shaped: its
native observations are ``agent_api.Observation`` objects, so no DUET dict is faked anywhere."""
from __future__ import annotations

import pytest

from harness_adapters.builtin.baselines import RandomAgent, ShortestAgent
from harness_adapters.loop import ActionError, Harness, run_batch
from tagavlm_plugin.agent_api import Action, CandidateView, Episode, NavAgent, Observation

LINE = {"a": ["b"], "b": ["a", "c"], "c": ["b", "d"], "d": ["c"]}
POSITIONS = {vp: (float(k), 0.0, 0.0) for k, vp in enumerate(LINE)}


class LineHarness(Harness):
    """Episodes on the line a-b-c-d; a move teleports along the path; the goal is d."""

    def __init__(self, starts):
        self.starts = list(starts)
        self.moves = []

    def start(self):
        self.at = list(self.starts)
        episodes = [Episode(f"e{i}", "line", s, 0.0, "walk to d") for i, s in enumerate(self.starts)]
        return episodes, [self._native(i) for i in range(len(self.starts))]

    def _native(self, i):
        here = self.at[i]
        return Observation(viewpoint=here, position=POSITIONS[here], instr_id=f"e{i}", scan="line",
                           candidates=tuple(CandidateView(n, POSITIONS[n], 0) for n in LINE[here]),
                           ground_truth_path=("a", "b", "c", "d"))

    def observe(self, active):
        return [self._native(i) for i in active]

    def move(self, i, ob, action, record):
        self.moves.append((i, list(action.path)))
        self.at[i] = action.path[-1]

    def to_observation(self, ob, privileged):
        return ob if privileged else Observation(**{**ob.__dict__, "ground_truth_path": None})


class Recorder(NavAgent):
    name = "recorder"
    typed_observations = True

    def __init__(self, plan):
        self.plan, self.seen = plan, []

    def reset_batch(self, episodes):
        pass

    def act_batch(self, observations, indices=None):
        self.seen.append((indices, list(observations)))
        return [Action.move(self.plan[o.viewpoint]) if o.viewpoint in self.plan else Action.stop_here()
                for o in observations]


def test_records_options_and_partial_batches():
    agent = Recorder({"a": ["b"], "b": ["c"]})
    records = run_batch(LineHarness(["a", "c"]), agent, max_decisions=5)
    assert [r.trajectory for r in records] == [[["a"], ["b"], ["c"]], [["c"]]]
    assert [r.decisions for r in records] == [3, 1]
    assert records[0].options == {0: 1, 1: 2, 2: 0} and records[1].options == {0: 0}
    assert [indices for indices, _ in agent.seen] == [None, [0], [0]]
    assert all(o.ground_truth_path is None for _, obs in agent.seen for o in obs)  # not privileged


def test_privileged_agents_get_the_ground_truth_and_the_budget_forces_a_stop():
    to_d = {"a": ["a", "b", "c", "d"], "b": ["b", "c", "d"], "c": ["c", "d"]}
    (record,) = run_batch(LineHarness(["a"]), ShortestAgent({"line": {v: {"d": p} for v, p in to_d.items()}}),
                          max_decisions=2)
    assert record.trajectory == [["a"], ["b"], ["c"]] and record.forced_stop


def test_a_hop_over_an_unobserved_edge_is_refused():
    with pytest.raises(ActionError, match="episode e0: hop b -> c is not an observed edge"):
        run_batch(LineHarness(["a"]), Recorder({"a": ["b", "c"]}))


def test_a_seeded_baseline_runs_on_typed_observations():
    records = run_batch(LineHarness(["a", "d"]), RandomAgent(seed=1, max_moves=2))
    assert all(len(r.trajectory) == 3 and not r.forced_stop for r in records)
