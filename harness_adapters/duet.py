"""Drop-in agent for a DUET checkout: any :class:`~tagavlm_plugin.agent_api.NavAgent` (TagaVLM by
default) behind DUET's agent contract (``../shared/docs/DESIGN.md`` §3, "DUET agent contract").

Inside DUET's ``main_nav.py`` (three lines, see README "Using TagaVLM inside DUET")::

    from harness_adapters.duet import TagaVLMDuetAgent as GMapNavAgent
    parser.add_argument("--tagavlm_config", default="eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml")
    # run DUET's usual evaluation (--test); the adapter builds TagaVLM from args.tagavlm_config

What the adapter does per batch (``rollout``): ``env.reset()`` once, one :class:`Episode` per
observation, then up to ``max_action_len`` rounds of ``agent.act_batch`` over the episodes that
have not stopped. A move teleports with ``env.env.sims[i].newEpisode`` to the action's last
viewpoint, looking along the view (``pointId``) in which that viewpoint was seen from the hop
before it, exactly as DUET's own ``make_equiv_action`` does; then ``env._get_obs()`` refreshes.
The agent sees copies of the observations without the privileged keys (``gt_path``,
``distance``, ``path_id``) unless it declares ``requires_privileged``.

Every hop of a move must be an edge the agent has observed (a candidate of a viewpoint it stood
on); an agent that asks for anything else gets a ``ValueError`` naming the episode and the hop,
because a silent teleport across the map would inflate every metric.
"""
from __future__ import annotations

import abc
import logging
from dataclasses import dataclass, field
from typing import Any, Sequence

from harness_adapters.builtin.candidates import view_elevation, view_heading
from harness_adapters.registry import AdapterInfo
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS, Action, Episode, NavAgent
from tagavlm_plugin.constants import MAX_DECISIONS

logger = logging.getLogger(__name__)

TAGAVLM_CONFIG_ARG = "tagavlm_config"
"""``args`` attribute holding the YAML that configures TagaVLM (an eval config or an agent config)."""
TAGAVLM_OVERRIDES_ARG = "tagavlm_set"
"""``args`` attribute holding ``key=value`` overrides applied to that YAML's agent options."""
MAX_ACTION_LEN_ARG = "max_action_len"
"""DUET's decision-budget argument."""


def view_angles(point_id: int) -> tuple[float, float]:
    """Absolute (heading, elevation) in radians of discrete view ``point_id`` (MatterSim convention)."""
    return view_heading(point_id), view_elevation(point_id)


def visible_observation(ob: dict, privileged: bool = False) -> dict:
    """A shallow copy of ``ob`` that an evaluation-mode agent may read (privileged keys removed)."""
    if privileged:
        return dict(ob)
    return {k: v for k, v in ob.items() if k not in PRIVILEGED_KEYS}


def episode_from_observation(ob: dict) -> Episode:
    """The :class:`Episode` an agent may know, built from a first observation's public keys."""
    try:
        return Episode(
            instr_id=str(ob["instr_id"]),
            scan=ob["scan"],
            start_viewpoint=ob["viewpoint"],
            heading=float(ob["heading"]),
            instruction=ob["instruction"],
        )
    except KeyError as exc:
        raise KeyError(f"observation lacks key {exc.args[0]!r} needed to start an episode "
                       f"(has: {sorted(ob)})") from None


@dataclass
class _EpisodeState:
    """What the adapter remembers of one running episode."""

    scan: str
    trajectory: dict[str, Any]
    seen_views: dict[str, dict[str, int]] = field(default_factory=dict)
    """viewpoint stood on -> {candidate viewpoint -> pointId in which it was seen}."""
    ended: bool = False

    def observe(self, ob: dict) -> None:
        views = self.seen_views.setdefault(ob["viewpoint"], {})
        for cand in ob["candidate"]:
            views.setdefault(cand["viewpointId"], int(cand["pointId"]))

    def check_path(self, start: str, path: Sequence[str], agent_name: str) -> None:
        """Raise unless every hop of ``path`` (from ``start``) is an observed edge."""
        prev = start
        for hop in path:
            if hop not in self.seen_views.get(prev, {}):
                raise ValueError(
                    f"agent {agent_name!r}, episode {self.trajectory['instr_id']}: hop {prev} -> {hop} "
                    f"of path {list(path)} is not an observed edge (viewpoints stood on: "
                    f"{sorted(self.seen_views)})"
                )
            prev = hop


class HarnessNavAgent(abc.ABC):
    """DUET-style evaluation loop around a :class:`NavAgent`; subclasses define how a move is made.

    Holds no harness imports, so it also runs on the built-in harness's DUET-compatible env.
    """

    def __init__(self, args: Any, env: Any, rank: int = 0, agent: NavAgent | None = None) -> None:
        self.args = args
        self.env = env
        self.rank = rank
        self.agent = agent if agent is not None else build_tagavlm_from_args(args)
        self.max_decisions = int(getattr(args, MAX_ACTION_LEN_ARG, None) or MAX_DECISIONS)
        agent_budget = getattr(self.agent, "max_decisions", None)
        if agent_budget is not None and agent_budget != self.max_decisions:
            logger.warning("args.%s=%d differs from the agent's max_decisions=%d; the agent's fall-back "
                           "at its budget may not run", MAX_ACTION_LEN_ARG, self.max_decisions, agent_budget)
        self.results: dict[str, dict[str, Any]] = {}
        self.feedback = "argmax"
        self.losses: list[float] = []

    # --- DUET's evaluation entry points -------------------------------------------------------

    def test(self, use_dropout: bool = False, feedback: str = "argmax", allow_cheat: bool = False,
             iters: int | None = None, viz: bool = False, **kwargs: Any) -> None:
        """Run the whole split (or ``iters`` batches) and keep one result per ``instr_id``.

        ``use_dropout``, ``allow_cheat`` and ``viz`` are accepted for DUET compatibility; an
        evaluation-mode agent has no dropout and never cheats, so they change nothing.
        """
        if feedback != "argmax":
            raise ValueError(f"feedback={feedback!r}: only greedy ('argmax') evaluation is supported")
        self.feedback = feedback
        self.env.reset_epoch(shuffle=iters is not None)
        self.results = {}
        self.losses = []
        if iters is not None:
            for _ in range(iters):
                for traj in self.rollout(**kwargs):
                    self.results[traj["instr_id"]] = traj
            return
        # DUET's rule: the env shows the whole split before repeating an instruction.
        while True:
            looped = False
            for traj in self.rollout(**kwargs):
                if traj["instr_id"] in self.results:
                    looped = True
                else:
                    self.results[traj["instr_id"]] = traj
            if looped:
                return

    def get_results(self, detailed_output: bool = False) -> list[dict[str, Any]]:
        """``[{'instr_id', 'trajectory': [[start_vp], [vps of decision 1], ...]}]`` for ``env.eval_metrics``."""
        out = []
        for instr_id, traj in self.results.items():
            item = {"instr_id": instr_id, "trajectory": traj["path"]}
            if detailed_output:
                item["details"] = traj["details"]
            out.append(item)
        return out

    def load(self, path: str) -> int:
        """DUET calls ``agent.load(args.resume_file)``; TagaVLM's weights come from its own config."""
        raise ValueError(f"resume_file {path!r}: TagaVLM loads its checkpoint from agent_options.checkpoint "
                         f"in args.{TAGAVLM_CONFIG_ARG}; leave --resume_file unset")

    def evaluate(self) -> tuple[dict[str, float], Any]:
        """``test()`` then the harness's own ``env.eval_metrics`` on the results (DUET's return value)."""
        self.test()
        return self.env.eval_metrics(self.get_results())

    def rollout(self, **kwargs: Any) -> list[dict[str, Any]]:
        """One batch: reset the env, let the agent decide until every element stops or the budget ends."""
        obs = self.env.reset()
        privileged = bool(getattr(self.agent, "requires_privileged", False))
        states = [
            _EpisodeState(scan=ob["scan"], trajectory={"instr_id": ob["instr_id"], "path": [[ob["viewpoint"]]],
                                                      "details": {"scores": []}})
            for ob in obs
        ]
        self.agent.reset_batch([episode_from_observation(ob) for ob in obs])
        for _ in range(self.max_decisions):
            active = [i for i, st in enumerate(states) if not st.ended]
            if not active:
                break
            for i in active:
                states[i].observe(obs[i])
            actions = self.agent.act_batch([visible_observation(obs[i], privileged) for i in active], indices=active)
            if len(actions) != len(active):
                raise ValueError(f"agent {self.agent.name!r} returned {len(actions)} actions for "
                                 f"{len(active)} observations")
            movers = []
            for i, action in zip(active, actions):
                st = states[i]
                if action.scores is not None:
                    st.trajectory["details"]["scores"].append({k: float(v) for k, v in action.scores.items()})
                if action.stop:
                    st.ended = True
                    continue
                movers.append((i, action))
            if movers:
                obs = self._execute(obs, movers, states)
        return [st.trajectory for st in states]

    @abc.abstractmethod
    def _execute(self, obs: list[dict], movers: list[tuple[int, Action]],
                 states: list[_EpisodeState]) -> list[dict]:
        """Move every ``(batch index, action)`` of ``movers`` in the simulator, record the path in
        ``states[i].trajectory``, and return fresh observations for the whole batch."""


class TagaVLMDuetAgent(HarnessNavAgent):
    """DUET's agent contract: ``TagaVLMDuetAgent(args, env, rank=0)``; ``test()``, ``rollout()``, ``get_results()``.

    ``agent`` defaults to TagaVLM built from ``args.tagavlm_config``; pass any NavAgent to run it
    (e.g. a baseline) inside DUET instead. Works for any ``env.batch_size``.
    """

    def _execute(self, obs: list[dict], movers: list[tuple[int, Action]],
                 states: list[_EpisodeState]) -> list[dict]:
        """Teleport each mover to its target, facing as DUET does, and return fresh observations."""
        sims = self.env.env.sims
        for i, action in movers:
            st = states[i]
            start = obs[i]["viewpoint"]
            st.check_path(start, action.path, self.agent.name)
            st.trajectory["path"].append(list(action.path))
            before_target = action.path[-2] if len(action.path) > 1 else start
            heading, elevation = view_angles(st.seen_views[before_target][action.path[-1]])
            sims[i].newEpisode([st.scan], [action.path[-1]], [heading], [elevation])
        return self.env._get_obs()


def build_tagavlm_from_args(args: Any) -> NavAgent:
    """TagaVLM configured by ``args.tagavlm_config`` (plus ``args.tagavlm_set`` overrides).

    The YAML may be one of our eval configs (its ``agent_options`` section is used) or a bare
    ``TagaVLMAgentConfig`` mapping. The model is imported lazily, so baselines run without torch.
    """
    path = getattr(args, TAGAVLM_CONFIG_ARG, None)
    if not path:
        raise ValueError(f"args.{TAGAVLM_CONFIG_ARG} is not set: add a --{TAGAVLM_CONFIG_ARG} argument "
                         f"naming a YAML (e.g. eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml), or pass agent=")
    from tagavlm_plugin.agent import TagaVLMAgent, load_agent_config

    config = load_agent_config(path, list(getattr(args, TAGAVLM_OVERRIDES_ARG, None) or []))
    return TagaVLMAgent.from_config(config)


ADAPTER = AdapterInfo(
    name="duet",
    description="DUET drop-in: TagaVLMDuetAgent(args, env, rank=0) wraps any NavAgent (TagaVLM by default); teleporting moves",
    agent_factory=f"{__name__}:TagaVLMDuetAgent",
)
"""Entry point of group ``tagavlm.harness_adapters`` (``setup.py``); the factory is the agent class."""
