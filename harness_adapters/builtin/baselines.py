"""Baseline agents behind the same :class:`NavAgent` contract as TagaVLM.

- ``ShortestAgent``: oracle, privileged (reads ``Observation.ground_truth_path``); one hop per decision along the
  geodesic shortest path to the goal, then stop. A sanity check of the harness: SR/OSR/SPL 100.
- ``RandomAgent``: seeded random walk; each decision moves to a uniformly drawn candidate
  (unvisited ones preferred) and it stops after ``max_moves`` moves (5, comparable with the R2R
  paper's random baseline, which walks five steps). Seeded per episode, so a result does not
  depend on batching or on resuming.
- ``StopAgent``: stops at once (a lower bound; its NE is the start-goal distance).
"""
from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from tagavlm_plugin.agent_api import Action, Episode, NavAgent, Observation, as_observation

DEFAULT_RANDOM_MOVES = 5
"""Moves of the random walk (the R2R paper's random baseline takes five forward steps)."""


class ShortestAgent(NavAgent):
    """Walks the shortest path to the ground-truth goal (needs privileged observations)."""

    name = "shortest"
    requires_privileged = True
    typed_observations = True

    def __init__(self, shortest_paths: Mapping[str, Mapping[str, Mapping[str, list[str]]]]) -> None:
        self.shortest_paths = shortest_paths

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self.episodes = list(episodes)

    def act_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None) -> list[Action]:
        actions = []
        for obs in (as_observation(ob, privileged=True) for ob in observations):
            if obs.ground_truth_path is None:
                raise KeyError("ShortestAgent needs the privileged ground-truth path ('gt_path' of a DUET observation)")
            goal = obs.ground_truth_path[-1]
            if obs.viewpoint == goal:
                actions.append(Action.stop_here())
            else:
                path = self.shortest_paths[obs.scan][obs.viewpoint].get(goal)
                if path is None:
                    raise ValueError(f"episode {obs.instr_id}: the goal {goal} is not reachable from "
                                     f"{obs.viewpoint} on the navigation graph of scan {obs.scan}")
                actions.append(Action.move(path[1:2]))
        return actions


@dataclass(frozen=True)
class RandomAgentOptions:
    """``agent_options`` of the ``random`` agent."""

    max_moves: int = DEFAULT_RANDOM_MOVES
    """Moves before it stops."""
    seed: int | None = None
    """Random seed; ``None`` takes the run's ``seed``."""

    def __post_init__(self) -> None:
        if self.max_moves < 0:
            raise ValueError(f"max_moves must be >= 0, got {self.max_moves}")


class RandomAgent(NavAgent):
    """Seeded random walk over the candidates, at most ``max_moves`` moves."""

    name = "random"
    typed_observations = True

    def __init__(self, seed: int = 0, max_moves: int = DEFAULT_RANDOM_MOVES) -> None:
        self.seed = seed
        self.max_moves = max_moves
        self._episodes: list[Episode] = []

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self._episodes = list(episodes)
        # A string seed is hashed deterministically (not with the per-process hash salt).
        self._rngs = [random.Random(f"{self.seed}:{ep.instr_id}") for ep in self._episodes]
        self._moves = [0] * len(self._episodes)
        self._visited = [{ep.start_viewpoint} for ep in self._episodes]

    def act_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None) -> list[Action]:
        indices = range(len(observations)) if indices is None else indices
        actions = []
        for k, obs in zip(indices, observations):
            candidates = as_observation(obs).candidate_viewpoints()
            if self._moves[k] >= self.max_moves or not candidates:
                actions.append(Action.stop_here())
                continue
            fresh = [c for c in candidates if c not in self._visited[k]]
            target = self._rngs[k].choice(fresh or candidates)
            self._moves[k] += 1
            self._visited[k].add(target)
            actions.append(Action.move([target]))
        return actions


class StopAgent(NavAgent):
    """Never moves."""

    name = "stop"
    typed_observations = True

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        pass

    def act_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None) -> list[Action]:
        return [Action.stop_here() for _ in observations]
