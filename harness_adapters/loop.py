"""The one episode loop every harness adapter runs (habitat-lab's ``Benchmark`` loop, batched).

Per batch: :meth:`Harness.start` gives the agent's episodes and the first native observations;
``agent.reset_batch(episodes)``; then up to ``max_decisions`` rounds of
``agent.act_batch(observations, indices)`` over the episodes that have not stopped (``indices``
given whenever the batch is partial). What a harness does differently sits behind
:class:`Harness`: how a batch starts, how a chosen path is walked in its simulator
(:meth:`Harness.move`: teleports in the built-in env, DUET's ``newEpisode`` like
``make_equiv_action``, MapGPT's ``makeAction`` rotations), how fresh observations are read, and
what it reports (the :class:`EpisodeRecord` each episode leaves, which the adapter turns into its
harness's result format).

The loop owns the rules every harness shares:

- the agent sees :class:`~tagavlm_plugin.agent_api.Observation` objects when it declares
  ``typed_observations`` (or the harness's observations are not dicts), else the native dicts;
  either way without the privileged keys
  (``gt_path``, ``distance``, ``path_id``) unless it declares ``requires_privileged``
  (:func:`~harness_adapters.observations.visible_observation`, the one filter);
- every hop of a move must be an edge the agent has observed, a candidate of a viewpoint it stood
  on (:meth:`EpisodeRecord.check_path`, the one hop check): a silent teleport across the map would
  inflate every metric;
- the episode ends at a stop or after the last decision (a move there is walked, then the episode
  is a forced stop, as DUET's budget);
- the grounding step (REVERIE): when the agent declares ``grounds_objects`` and the episode's final
  typed observation has ``objects`` (not ``None``), ``agent.ground_batch(final observations,
  indices)`` names the object of every episode that ended, once per episode, the episodes that
  ended at the same decision in one call; a forced stop is first observed again at its final
  viewpoint. An empty ``objects`` gives ``None`` without asking the agent; an id that is not one of
  the final objects is refused (:class:`ActionError`). The answer is
  :attr:`EpisodeRecord.pred_obj_id`. A harness without objects sees no extra call at all.
"""
from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from tagavlm_plugin.agent_api import Action, Episode, NavAgent, Observation
from tagavlm_plugin.constants import MAX_DECISIONS

from .observations import from_duet, visible_observation


class ActionError(ValueError):
    """An agent returned an action the harness cannot execute; the message names the episode."""


@dataclass
class EpisodeRecord:
    """What one episode of a batch produced, in no harness's format."""

    instr_id: str
    scan: str
    trajectory: list[list[str]]
    """DUET's ``[[start], [viewpoints walked by decision 1], ...]``."""
    decisions: int = 0
    forced_stop: bool = False
    """True when the budget ran out before the agent chose stop."""
    scores: list[dict | None] = field(default_factory=list)
    """The agent's optional per-decision action scores."""
    options: dict[int, int] = field(default_factory=dict)
    """Decision ``t`` -> MapGPT's option: 0 = stop, ``k`` = the ``k``-th candidate (1-based) of that
    decision's observation (a multi-hop action by its first hop)."""
    seen_views: dict[str, dict[str, int]] = field(default_factory=dict)
    """Viewpoint stood on -> {candidate viewpoint -> view index in which it was seen}."""
    pred_obj_id: str | None = None
    """The grounding step's answer (an id of the final observation's objects); ``None``: no prediction."""

    def observe(self, ob: Observation) -> None:
        views = self.seen_views.setdefault(ob.viewpoint, {})
        for cand in ob.candidates or ():
            views.setdefault(cand.viewpoint, cand.view_index)

    def check_path(self, start: str, path: Sequence[str], agent_name: str) -> None:
        """Raise :class:`ActionError` unless every hop of ``path`` (from ``start``) is an observed edge."""
        prev = start
        for hop in path:
            if hop not in self.seen_views.get(prev, {}):
                raise ActionError(
                    f"agent {agent_name!r}, episode {self.instr_id}: hop {prev} -> {hop} is not an observed edge "
                    f"(path {list(path)}; viewpoints stood on: {sorted(self.seen_views)})"
                )
            prev = hop

    def view_toward(self, path_start: str, path: Sequence[str]) -> int:
        """The view in which the last hop of ``path`` was seen from the viewpoint before it."""
        before_target = path[-2] if len(path) > 1 else path_start
        return self.seen_views[before_target][path[-1]]


def option_index(ob: Observation, action: Action) -> int:
    """MapGPT's ``a_t`` of one decision (see :attr:`EpisodeRecord.options`)."""
    if action.stop:
        return 0
    return ob.candidate_viewpoints().index(action.path[0]) + 1


class Harness(abc.ABC):
    """The harness-specific part of the loop: one batch of one simulator."""

    @abc.abstractmethod
    def start(self) -> tuple[list[Episode], list[Any]]:
        """Start a batch: the agent's episodes and the first native observation of each element."""

    @abc.abstractmethod
    def observe(self, active: Sequence[int]) -> list[Any]:
        """Fresh native observations of batch elements ``active`` (after their moves)."""

    @abc.abstractmethod
    def move(self, i: int, ob: Any, action: Action, record: EpisodeRecord) -> None:
        """Walk element ``i`` along ``action.path`` (already checked to follow observed edges) from
        where native observation ``ob`` stands."""

    def to_observation(self, ob: Any, privileged: bool) -> Observation:
        """The typed observation of native ``ob`` (DUET-shaped dicts by default)."""
        return from_duet(ob, privileged)


def _ground(agent: NavAgent, records: Sequence[EpisodeRecord], ended: Sequence[tuple[int, Observation]],
            batch_size: int) -> None:
    """The grounding step for the episodes ``ended`` at one decision: ``(batch index, final observation)``."""
    asked = []
    for i, ob in ended:
        if ob.objects:
            asked.append((i, ob))
    if not asked:
        return
    indices = [i for i, _ in asked]
    answers = agent.ground_batch([ob for _, ob in asked], None if len(asked) == batch_size else indices)
    if len(answers) != len(asked):
        raise ActionError(f"agent {agent.name!r} returned {len(answers)} object ids for {len(asked)} observations")
    for (i, ob), answer in zip(asked, answers):
        ids = [o.obj_id for o in ob.objects]
        if answer is not None and answer not in ids:
            raise ActionError(f"agent {agent.name!r}, episode {records[i].instr_id}: object {answer!r} is not one "
                              f"of the objects visible from {ob.viewpoint} ({', '.join(ids)})")
        records[i].pred_obj_id = answer


def run_batch(harness: Harness, agent: NavAgent, max_decisions: int = MAX_DECISIONS) -> list[EpisodeRecord]:
    """Run one batch of ``harness`` to the end with ``agent``; one record per element, in order."""
    if max_decisions < 1:
        raise ValueError(f"max_decisions must be >= 1, got {max_decisions}")
    episodes, native = harness.start()
    agent.reset_batch(episodes)
    records = [EpisodeRecord(ep.instr_id, ep.scan, [[ep.start_viewpoint]]) for ep in episodes]
    privileged = bool(getattr(agent, "requires_privileged", False))
    typed = bool(getattr(agent, "typed_observations", False))
    grounds = bool(getattr(agent, "grounds_objects", False))
    active = list(range(len(episodes)))
    for decision in range(max_decisions):
        if not active:
            break
        current = native if decision == 0 else harness.observe(active)
        observations = [harness.to_observation(ob, privileged) for ob in current]
        for i, ob in zip(active, observations):
            records[i].observe(ob)
        shown = [typed_ob if typed or not isinstance(ob, Mapping) else visible_observation(ob, privileged)
                 for typed_ob, ob in zip(observations, current)]
        indices = None if len(active) == len(episodes) else list(active)
        actions = agent.act_batch(shown, indices)
        if len(actions) != len(active):
            raise ActionError(f"agent {agent.name!r} returned {len(actions)} actions for {len(active)} observations")
        last = decision == max_decisions - 1
        still_active = []
        ended: list[tuple[int, Observation]] = []  # (batch index, final observation): stopped here
        forced: list[int] = []  # moved at the last decision: observed again below (grounding only)
        for i, ob, native_ob, action in zip(active, observations, current, actions):
            record = records[i]
            record.decisions += 1
            record.scores.append(action.scores)
            if not action.stop:
                record.check_path(ob.viewpoint, action.path, agent.name)
            record.options[decision] = option_index(ob, action)
            if action.stop:
                # An observation without objects means a harness without them: nothing to ground.
                if grounds and ob.objects is not None:
                    ended.append((i, ob))
                continue
            harness.move(i, native_ob, action, record)
            record.trajectory.append(list(action.path))
            if last:
                record.forced_stop = True
                if grounds and ob.objects is not None:
                    forced.append(i)
            else:
                still_active.append(i)
        if forced:
            finals = [harness.to_observation(ob, privileged) for ob in harness.observe(forced)]
            ended += [(i, ob) for i, ob in zip(forced, finals) if ob.objects is not None]
            ended.sort(key=lambda pair: pair[0])
        if ended:
            _ground(agent, records, ended, len(episodes))
        active = still_active
    return records
