"""Baseline agents behind the same :class:`NavAgent` contract as TagaVLM.

- ``ShortestAgent``: oracle, privileged (reads ``Observation.ground_truth_path``); one hop per decision along the
  geodesic shortest path to the goal, then stop. A sanity check of the harness: SR/OSR/SPL 100. On
  REVERIE (``Observation.goal_viewpoints`` given) the goal is the goal viewpoint nearest to the start
  (geodesic, chosen once per episode; ties in ``goal_viewpoints`` order); with ``oracle_object`` it
  grounds the privileged ``target_object`` when it is among the final objects: SR = RGS = 100.
- ``RandomAgent``: seeded random walk; each decision moves to a uniformly drawn candidate
  (unvisited ones preferred) and it stops after ``max_moves`` moves (5, comparable with the R2R
  paper's random baseline, which walks five steps); on a grounding task it then names a uniformly
  drawn visible object. Seeded per episode, so a result does not depend on batching or on resuming.
- ``StopAgent``: stops at once (a lower bound; its NE is the start-goal distance); grounds nothing.
"""
from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from tagavlm_plugin.agent_api import Action, Episode, NavAgent, Observation, as_observation

DEFAULT_RANDOM_MOVES = 5
"""Moves of the random walk (the R2R paper's random baseline takes five forward steps)."""


@dataclass(frozen=True)
class ShortestAgentOptions:
    """``agent_options`` of the ``shortest`` agent."""

    oracle_object: bool = False
    """Ground the target object (privileged) at the end of a grounding task's episode: RGS = SR."""


class ShortestAgent(NavAgent):
    """Walks the shortest path to the ground-truth goal (needs privileged observations)."""

    name = "shortest"
    requires_privileged = True
    typed_observations = True

    def __init__(self, shortest_paths: Mapping[str, Mapping[str, Mapping[str, list[str]]]],
                 shortest_distances: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
                 oracle_object: bool = False) -> None:
        self.shortest_paths = shortest_paths
        self.shortest_distances = shortest_distances
        self.oracle_object = oracle_object
        # Instance-level: without the oracle it predicts nothing, so the loop need not ask.
        self.grounds_objects = oracle_object  # type: ignore[misc]
        self._goals: dict[int, str] = {}

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self.episodes = list(episodes)
        self._goals = {}

    def _goal(self, k: int, obs: Observation) -> str:
        """The episode's goal: the ground truth's end, or (REVERIE) the nearest goal viewpoint from the start."""
        if obs.goal_viewpoints is None:
            if obs.ground_truth_path is None:
                raise KeyError("ShortestAgent needs the privileged ground-truth path ('gt_path' of a DUET observation)")
            return obs.ground_truth_path[-1]
        if k not in self._goals:
            if self.shortest_distances is None:
                raise ValueError("ShortestAgent needs shortest_distances to choose among goal viewpoints")
            from_start = self.shortest_distances[obs.scan][obs.viewpoint]
            reachable = [vp for vp in obs.goal_viewpoints if vp in from_start]
            if not reachable:
                raise ValueError(f"episode {obs.instr_id}: no goal viewpoint ({', '.join(obs.goal_viewpoints)}) is "
                                 f"reachable from {obs.viewpoint} on the navigation graph of scan {obs.scan}")
            self._goals[k] = min(reachable, key=lambda vp: from_start[vp])  # the first on ties
        return self._goals[k]

    def act_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None) -> list[Action]:
        indices = range(len(observations)) if indices is None else indices
        actions = []
        for k, obs in zip(indices, (as_observation(ob, privileged=True) for ob in observations)):
            goal = self._goal(k, obs)
            if obs.viewpoint == goal:
                actions.append(Action.stop_here())
            else:
                path = self.shortest_paths[obs.scan][obs.viewpoint].get(goal)
                if path is None:
                    raise ValueError(f"episode {obs.instr_id}: the goal {goal} is not reachable from "
                                     f"{obs.viewpoint} on the navigation graph of scan {obs.scan}")
                actions.append(Action.move(path[1:2]))
        return actions

    def ground_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None
                     ) -> list[str | None]:
        """The privileged target when it is visible (``oracle_object``), else no prediction."""
        if not self.oracle_object:
            return [None for _ in observations]
        return [ob.target_object if ob.target_object in {o.obj_id for o in ob.objects or ()} else None
                for ob in observations]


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
    grounds_objects = True

    def __init__(self, seed: int = 0, max_moves: int = DEFAULT_RANDOM_MOVES) -> None:
        self.seed = seed
        self.max_moves = max_moves
        self._episodes: list[Episode] = []

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self._episodes = list(episodes)
        # A string seed is hashed deterministically (not with the per-process hash salt).
        self._rngs = [random.Random(f"{self.seed}:{ep.instr_id}") for ep in self._episodes]
        self._object_rngs = [random.Random(f"{self.seed}:{ep.instr_id}:object") for ep in self._episodes]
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

    def ground_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None
                     ) -> list[str | None]:
        """A uniformly drawn visible object (its own per-episode seed: the walk's draws are untouched)."""
        indices = range(len(observations)) if indices is None else indices
        return [self._object_rngs[k].choice(ob.objects).obj_id if ob.objects else None
                for k, ob in zip(indices, observations)]


class StopAgent(NavAgent):
    """Never moves."""

    name = "stop"
    typed_observations = True

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        pass

    def act_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None) -> list[Action]:
        return [Action.stop_here() for _ in observations]
