"""Drive any :class:`~tagavlm_plugin.agent_api.NavAgent` on an :class:`R2RBatchEnv`.

The episode loop is :func:`harness_adapters.loop.run_batch`; :class:`BuiltinHarness` is this
env's part of it: ``env.reset(batch)`` starts a batch, a move's ``path`` is teleported hop by hop,
facing after each hop the view in which its target was seen (DUET's teleport), and each hop's
``[viewpoint, heading, elevation]`` goes into the episode's submission. Results come back as
:class:`EpisodeResult` (``results.jsonl``'s lines). On an env with ``object_boxes`` (REVERIE) the
observations list the visible objects, the loop's grounding step runs, and every result carries
``pred_obj_id``.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from tagavlm_plugin.agent_api import Action, NavAgent
from tagavlm_plugin.constants import MAX_DECISIONS

from .. import loop
from ..loop import ActionError, EpisodeRecord, Harness
from ..observations import visible_observation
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
    pred_obj_id: str | None = None
    """The predicted object (grounding tasks); ``None``: no prediction."""
    grounding: bool = False
    """True on a grounding task (REVERIE): the record carries ``pred_obj_id`` (R2R's records do not)."""

    def to_json(self) -> dict:
        out = {"instr_id": self.instr_id, "scan": self.scan, "trajectory": self.trajectory,
               "submission": self.submission, "decisions": self.decisions, "forced_stop": self.forced_stop}
        if self.grounding:
            out["pred_obj_id"] = self.pred_obj_id
        return out


class BuiltinHarness(Harness):
    """The built-in env behind the loop: moves teleport hop by hop, facing the view in which the
    hop's target was seen (DUET's teleport), and each hop's pose goes into the submission."""

    def __init__(self, env: R2RBatchEnv, items: Sequence[dict]) -> None:
        self.env = env
        self.items = list(items)
        self.submissions: list[list[list]] = []

    @property
    def grounding(self) -> bool:
        """Whether the observations list objects (the env has REVERIE's boxes): the grounding step runs."""
        return self.env.object_boxes is not None

    def start(self) -> tuple[list, list[dict]]:
        observations = self.env.reset(self.items)
        self.submissions = []
        for i, item in enumerate(self.items):
            state = self.env.env.sims[i].getState()[0]
            self.submissions.append([[item["path"][0], state.heading, state.elevation]])
        return [to_agent_episode(item) for item in self.items], observations

    def observe(self, active: Sequence[int]) -> list[dict]:
        return [self.env.observation(i) for i in active]

    def move(self, i: int, ob: dict, action: Action, record: EpisodeRecord) -> None:
        sim = self.env.env.sims[i]
        graph = self.env.connectivity.graph(sim.scan)
        for hop in action.path:
            view_index = view_toward(graph, sim.viewpoint, hop)
            self.env.teleport(i, hop, view_index)
            self.submissions[i].append([hop, view_heading(view_index), view_elevation(view_index)])


def run_batch(env: R2RBatchEnv, agent: NavAgent, items: Sequence[dict],
              max_decisions: int = MAX_DECISIONS) -> list[EpisodeResult]:
    """Run one batch of at most ``env.batch_size`` episodes to the end; results in ``items`` order."""
    harness = BuiltinHarness(env, items)
    records = loop.run_batch(harness, agent, max_decisions)
    return [EpisodeResult(item["instr_id"], item["scan"], record.trajectory, submission, record.decisions,
                          record.forced_stop, record.scores, record.pred_obj_id, harness.grounding)
            for item, record, submission in zip(items, records, harness.submissions)]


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


strip_privileged = visible_observation
"""A copy of a DUET observation without the keys an evaluation-mode agent must not read."""

__all__ = ["ActionError", "BuiltinHarness", "EpisodeResult", "run_batch", "run_episodes", "strip_privileged"]
