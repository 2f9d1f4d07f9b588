"""Drop-in agent for a MapGPT checkout: any NavAgent (TagaVLM by default) behind MapGPT's
batch-1 rollout contract, moving the simulator the way MapGPT does.

Inside MapGPT's ``vln/main_gpt.py`` (see README "MapGPT")::

    from harness_adapters.mapgpt import TagaVLMMapGPTAgent as GPTNavAgent
    parser.add_argument("--tagavlm_config", default="eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml")
    # run MapGPT's usual evaluation; the adapter builds TagaVLM from args.tagavlm_config

MapGPT's simulator is not teleported: each hop rotates the camera to the discrete view
(``pointId``) in which the next viewpoint is listed, elevation first (``makeAction([0], [0], [±1])``)
then heading, turning the short way round (``makeAction([0], [±1], [0])``), and then steps with
``makeAction([idx], [0], [0])``, ``idx`` being the viewpoint's position in the simulator's
navigable list at that view. MatterSim's signature is ``makeAction(index, heading, elevation)``.
A global action of several hops is executed hop by hop, refreshing the observation after each, so
every hop is a real simulator move from where the agent stands.
"""
from __future__ import annotations

from typing import Any

from harness_adapters.duet import HarnessNavAgent, _EpisodeState
from harness_adapters.registry import AdapterInfo
from tagavlm_plugin.agent_api import Action
from tagavlm_plugin.constants import VIEWS_PER_ROW

_TURN_RIGHT = ([0], [1], [0])
_TURN_LEFT = ([0], [-1], [0])
_LOOK_UP = ([0], [0], [1])
_LOOK_DOWN = ([0], [0], [-1])


class TagaVLMMapGPTAgent(HarnessNavAgent):
    """MapGPT's agent contract (``test``, ``rollout``, ``get_results``) with rotate-then-move actions.

    MapGPT runs at batch size 1; this adapter also handles larger batches (each element moved in turn).
    """

    def rollout(self, train_ml: Any = None, train_rl: bool = False, reset: bool = True, **kwargs: Any) -> list[dict]:
        """MapGPT's signature; training arguments are refused, the rollout always resets the env."""
        if train_ml is not None or train_rl:
            raise ValueError("TagaVLMMapGPTAgent evaluates only: train_ml/train_rl must be unset")
        if not reset:
            raise ValueError("TagaVLMMapGPTAgent.rollout(reset=False) is not supported: each batch starts fresh")
        return super().rollout(**kwargs)

    def evaluate(self) -> tuple[dict[str, float], Any]:
        """``test()`` then MapGPT's ``env.eval_metrics(preds, dataset)`` (its second argument is the split name)."""
        self.test()
        return self.env.eval_metrics(self.get_results(), getattr(self.env, "name", None))

    def _execute(self, obs: list[dict], movers: list[tuple[int, Action]],
                 states: list[_EpisodeState]) -> list[dict]:
        for i, action in movers:
            st = states[i]
            st.check_path(obs[i]["viewpoint"], action.path, self.agent.name)
            for hop in action.path:
                self._step_to(i, obs[i], hop)
                obs = self.env._get_obs()
            st.trajectory["path"].append(list(action.path))
        return obs

    def _step_to(self, i: int, ob: dict, target: str) -> None:
        """Rotate sim ``i`` to the view listing ``target`` and step there."""
        sim = self.env.env.sims[i]
        cand = next((c for c in ob["candidate"] if c["viewpointId"] == target), None)
        if cand is None:
            raise ValueError(f"episode {ob['instr_id']}: {target} is not a candidate of {ob['viewpoint']}")
        point_id = int(cand["pointId"])
        state = sim.getState()[0]
        row, target_row = state.viewIndex // VIEWS_PER_ROW, point_id // VIEWS_PER_ROW
        for _ in range(abs(target_row - row)):
            sim.makeAction(*(_LOOK_UP if target_row > row else _LOOK_DOWN))
        right_turns = (point_id - sim.getState()[0].viewIndex) % VIEWS_PER_ROW
        turn, count = (_TURN_RIGHT, right_turns) if right_turns <= VIEWS_PER_ROW // 2 else \
            (_TURN_LEFT, VIEWS_PER_ROW - right_turns)
        for _ in range(count):
            sim.makeAction(*turn)
        state = sim.getState()[0]
        if state.viewIndex != point_id:
            raise RuntimeError(f"episode {ob['instr_id']}: camera at view {state.viewIndex} after turning, "
                               f"expected {point_id}")
        nav_ids = [loc.viewpointId for loc in state.navigableLocations]
        if target not in nav_ids[1:]:
            raise RuntimeError(f"episode {ob['instr_id']}: {target} is not navigable at view {point_id} "
                               f"of {ob['viewpoint']} (navigable: {nav_ids[1:]})")
        sim.makeAction([nav_ids.index(target, 1)], [0], [0])
        arrived = sim.getState()[0].location.viewpointId
        if arrived != target:
            raise RuntimeError(f"episode {ob['instr_id']}: stepped to {arrived}, expected {target}")


ADAPTER = AdapterInfo(
    name="mapgpt",
    description="MapGPT drop-in: TagaVLMMapGPTAgent(args, env) with MapGPT's batch-1 contract; rotate-then-move actions",
    agent_factory=f"{__name__}:TagaVLMMapGPTAgent",
)
"""Entry point of group ``tagavlm.harness_adapters`` (``setup.py``); the factory is the agent class."""
