"""FloydGraph against true shortest paths on real R2R map states (docs/FIDELITY.md row 5, issue 29).

Walks every episode of a split through the built-in harness (its candidates, its teleport rule) with
two walkers — the ground-truth path, and the built-in random baseline with a fixed seed — and, at
every decision, builds the agent's map as ``TagaVLMAgent`` does (``TopoMap.update`` with the
observation's candidates) and compares ``floyd_distance_matrix`` (DUET's ``FloydGraph``) with
``distance_matrix`` (true shortest paths through visited nodes) over the prompt's nodes.

    PYTHONPATH=. python benchmarks/floyd_r2r.py --data-dir $DATA --split val_unseen
    PYTHONPATH=. python benchmarks/floyd_r2r.py --quick   # a tiny synthetic world instead of R2R (CI)
"""
from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from harness_adapters.builtin.baselines import RandomAgent
from harness_adapters.builtin.env import R2RBatchEnv
from harness_adapters.builtin.runner import run_episodes
from tagavlm_plugin.agent_api import Action, Episode, NavAgent
from tagavlm_plugin.constants import MAX_DECISIONS
from tagavlm_plugin.topo_map import CandidateObs, TopoMap

WALKERS = ("ground_truth", "random")
RANDOM_SEED = 0
RANDOM_MOVES = MAX_DECISIONS - 1
"""The random walker moves until the decision budget (longer walks, more map states)."""
QUICK_WORLD = {"seen_houses": 1, "unseen_houses": 1, "train_paths_per_house": 1, "val_paths_per_house": 2}
"""``--quick``: a synthetic world laid out like R2R (connectivity + annotations, no images)."""


@dataclass
class FloydComparison:
    walker: str
    episodes: int = 0
    states: int = 0
    """Map states compared: one per decision of every episode."""
    states_differing: int = 0
    """States where some pair differs by more than 1e-6 m."""
    max_abs_difference_m: float = 0.0
    """Largest |floyd - exact| over every pair of every state."""


class _MapComparer(NavAgent):
    """Builds each episode's map from the observations and compares the two distance sources, then
    acts as the ground-truth walker or as ``inner`` (the random baseline)."""

    requires_privileged = True  # the ground-truth walker reads ``gt_path``

    def __init__(self, result: FloydComparison, inner: NavAgent | None = None) -> None:
        self.result, self.inner = result, inner
        self.name = result.walker

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self._maps = [TopoMap() for _ in episodes]
        self._steps = [0] * len(episodes)
        self.result.episodes += len(episodes)
        if self.inner is not None:
            self.inner.reset_batch(episodes)

    def act_batch(self, observations: Sequence[dict], indices: Sequence[int] | None = None) -> list[Action]:
        indices = list(range(len(observations))) if indices is None else list(indices)
        for k, ob in zip(indices, observations):
            topo = self._maps[k]
            topo.update(ob["viewpoint"], ob["position"],
                        [CandidateObs(c["viewpointId"], c["position"], int(c["pointId"])) for c in ob["candidate"]])
            order = topo.node_order()
            gap = float(np.abs(topo.floyd_distance_matrix(order) - topo.distance_matrix(order)).max())
            self.result.states += 1
            self.result.states_differing += gap > 1e-6
            self.result.max_abs_difference_m = max(self.result.max_abs_difference_m, gap)
        if self.inner is not None:
            return self.inner.act_batch(observations, indices)
        actions = []
        for k, ob in zip(indices, observations):
            self._steps[k] += 1
            path = ob["gt_path"]
            actions.append(Action.stop_here() if self._steps[k] >= len(path) else Action.move([path[self._steps[k]]]))
        return actions


def compare(data_dir: str, split: str, walker: str, max_episodes: int | None = None,
            batch_size: int = 8) -> FloydComparison:
    """Walk the first ``max_episodes`` episodes of ``split`` (all when None) with ``walker``."""
    if walker not in WALKERS:
        raise ValueError(f"walker must be one of {WALKERS}, got {walker!r}")
    env = R2RBatchEnv(data_dir, split, batch_size=batch_size)
    items = env.data if max_episodes is None else env.data[:max_episodes]
    result = FloydComparison(walker)
    inner = RandomAgent(seed=RANDOM_SEED, max_moves=RANDOM_MOVES) if walker == "random" else None
    run_episodes(env, _MapComparer(result, inner), items)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="../shared/data")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--max-episodes", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="a tiny synthetic world (no R2R data needed)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = args.data_dir
        if args.quick:
            from harness_adapters.synthetic.world import WorldConfig, generate_world

            data_dir = str(generate_world(Path(tmp) / "world", WorldConfig(**QUICK_WORLD), images=False).root)
        for walker in WALKERS:
            print(json.dumps(asdict(compare(data_dir, args.split, walker, args.max_episodes))), flush=True)


if __name__ == "__main__":
    main()
