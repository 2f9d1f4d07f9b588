"""The agent contract every harness drives: ``reset`` an episode, then ``act`` on observations.

Observations are DUET-shaped dicts (``../shared/docs/DESIGN.md`` §3): ``instr_id``, ``scan``,
``viewpoint``, ``viewIndex``, ``position``, ``heading``, ``elevation``, ``candidate`` (list of
dicts with ``viewpointId, pointId, idx, heading, elevation, scanId, position``),
``navigableLocations``, ``instruction``, and the privileged ``gt_path`` / ``distance``, which only
agents with ``requires_privileged = True`` may read (harnesses strip them for the others).

An :class:`Action` is either stop or a move along ``path``: the viewpoints the harness walks
through, each hop a graph edge from the previous position, ending at the chosen node. A global
action (backtracking to a node seen earlier) is a multi-hop path; a local one has one hop.

Harnesses call ``act_batch`` at most ``max_decisions`` times per episode and end the episode
after the last one, whether or not it was a stop; batches may mix episodes at different steps,
and an element that has stopped is no longer passed in.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import ClassVar, Sequence

PRIVILEGED_KEYS = ("gt_path", "distance", "path_id")
"""Observation keys an evaluation-mode agent must never read (``path_id`` leaks episode identity)."""


@dataclass(frozen=True)
class Episode:
    """What an agent may know at the start of an episode."""

    instr_id: str
    scan: str
    start_viewpoint: str
    heading: float
    instruction: str


@dataclass
class Action:
    """One decision. ``path`` is empty for stop; otherwise hops ending at the target node."""

    stop: bool
    path: list[str] = field(default_factory=list)
    scores: dict[str, float] | None = None
    """Optional probability per valid action, keyed by ``"stop"`` or a viewpoint id."""

    def __post_init__(self) -> None:
        if self.stop and self.path:
            raise ValueError("a stop action has no path")
        if not self.stop and not self.path:
            raise ValueError("a move action needs a non-empty path")

    @property
    def target(self) -> str | None:
        return None if self.stop else self.path[-1]

    @classmethod
    def stop_here(cls, scores: dict[str, float] | None = None) -> "Action":
        return cls(stop=True, path=[], scores=scores)

    @classmethod
    def move(cls, path: Sequence[str], scores: dict[str, float] | None = None) -> "Action":
        return cls(stop=False, path=list(path), scores=scores)


class NavAgent(abc.ABC):
    """Base class of every agent (baselines and TagaVLM).

    Subclasses implement :meth:`reset_batch` and :meth:`act_batch`. ``observations[i]`` in
    ``act_batch`` belongs to ``episodes[i]`` of the last ``reset_batch`` unless the harness passes
    ``indices`` (positions into that episode list) for a partial batch.
    """

    name: ClassVar[str] = "agent"
    requires_privileged: ClassVar[bool] = False

    @abc.abstractmethod
    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        """Start new episodes; forget everything about earlier ones."""

    @abc.abstractmethod
    def act_batch(self, observations: Sequence[dict], indices: Sequence[int] | None = None) -> list[Action]:
        """One decision for each observation (``indices`` maps them onto the reset episodes)."""

    def reset(self, episode: Episode) -> None:
        self.reset_batch([episode])

    def act(self, observation: dict) -> Action:
        return self.act_batch([observation])[0]
