"""Drive any :class:`~tagavlm_plugin.agent_api.NavAgent` on an :class:`R2RBatchEnv`.

Per batch: ``env.reset(batch)``, ``agent.reset_batch(episodes)``, then up to ``max_decisions``
rounds of ``agent.act_batch(observations, indices)`` over the episodes that have not stopped
(``indices`` given whenever the batch is partial). A move's ``path`` is walked hop by hop; each hop
must be a graph edge from where the agent stands, and after it the agent faces the view in which
the hop's target was seen (DUET's teleport). The episode ends at a stop or after the last decision
(forced stop, as DUET's budget). Agents with ``requires_privileged = False`` never see
``gt_path`` / ``distance`` / ``path_id``.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from tagavlm_plugin.agent_api import PRIVILEGED_KEYS, Action, NavAgent
from tagavlm_plugin.constants import MAX_DECISIONS

from .candidates import view_elevation, view_heading, view_toward
from .env import R2RBatchEnv
from .episodes import to_agent_episode


@dataclass
class EpisodeResult:
    """What one episode produced: DUET's nested trajectory and the flattened submission triples."""

    instr_id: str
    scan: str
    trajectory: list[list[str]]
    """DUET's ``[[start], [viewpoints walked by decision 1], ...]``."""
    submission: list[list]
    """Flattened ``[[viewpoint, heading, elevation], ...]`` from the start, one triple per hop."""
    decisions: int = 0
    forced_stop: bool = False
    """True when the budget ran out before the agent chose stop."""
    scores: list[dict | None] = field(default_factory=list)
    """The agent's optional per-decision action scores."""

    def to_json(self) -> dict:
        return {"instr_id": self.instr_id, "scan": self.scan, "trajectory": self.trajectory,
                "submission": self.submission, "decisions": self.decisions, "forced_stop": self.forced_stop}


def strip_privileged(observation: dict) -> dict:
    """A copy of a DUET observation without the keys an evaluation-mode agent must not read."""
    return {k: v for k, v in observation.items() if k not in PRIVILEGED_KEYS}


class ActionError(ValueError):
    """An agent returned an action the harness cannot execute; the message names the episode."""


def _execute(env: R2RBatchEnv, i: int, action: Action, result: EpisodeResult) -> None:
    sim = env.env.sims[i]
    graph = env.connectivity.graph(sim.scan)
    walked: list[str] = []
    for hop in action.path:
        here = sim.viewpoint
        if not graph.is_edge(here, hop):
            raise ActionError(
                f"episode {result.instr_id}: action path {action.path} hop {here} -> {hop} is not an edge of the "
                f"navigation graph of scan {graph.scan}"
            )
        view_index = view_toward(graph, here, hop)
        env.teleport(i, hop, view_index)
        walked.append(hop)
        result.submission.append([hop, view_heading(view_index), view_elevation(view_index)])
    result.trajectory.append(walked)


def run_batch(env: R2RBatchEnv, agent: NavAgent, items: Sequence[dict],
              max_decisions: int = MAX_DECISIONS) -> list[EpisodeResult]:
    """Run one batch of at most ``env.batch_size`` episodes to the end; results in ``items`` order."""
    if max_decisions < 1:
        raise ValueError(f"max_decisions must be >= 1, got {max_decisions}")
    observations = env.reset(list(items))
    agent.reset_batch([to_agent_episode(item) for item in items])
    results = []
    for i, item in enumerate(items):
        state = env.env.sims[i].getState()[0]
        results.append(EpisodeResult(item["instr_id"], item["scan"], [[item["path"][0]]],
                                     [[item["path"][0], state.heading, state.elevation]]))
    active = list(range(len(items)))
    privileged = agent.requires_privileged
    for decision in range(max_decisions):
        if not active:
            break
        current = [observations[i] if decision == 0 else env.observation(i) for i in active]
        batch_obs = current if privileged else [strip_privileged(obs) for obs in current]
        indices = None if len(active) == len(items) else list(active)
        actions = agent.act_batch(batch_obs, indices)
        if len(actions) != len(active):
            raise ActionError(f"agent {agent.name!r} returned {len(actions)} actions for {len(active)} observations")
        still_active = []
        last = decision == max_decisions - 1
        for i, action in zip(active, actions):
            result = results[i]
            result.decisions += 1
            result.scores.append(action.scores)
            if action.stop:
                continue
            _execute(env, i, action, result)
            if last:
                result.forced_stop = True
            else:
                still_active.append(i)
        active = still_active
    return results


def run_episodes(env: R2RBatchEnv, agent: NavAgent, items: Iterable[dict], max_decisions: int = MAX_DECISIONS,
                 on_result: Callable[[EpisodeResult], None] | None = None) -> list[EpisodeResult]:
    """Run ``items`` in batches of ``env.batch_size`` (the last one partial); ``on_result`` per episode."""
    out: list[EpisodeResult] = []
    chunk: list[dict] = []

    def flush() -> None:
        for result in run_batch(env, agent, chunk, max_decisions):
            out.append(result)
            if on_result is not None:
                on_result(result)
        chunk.clear()

    for item in items:
        chunk.append(item)
        if len(chunk) == env.batch_size:
            flush()
    if chunk:
        flush()
    return out
