"""Drop-in agent for a DUET checkout: any :class:`~tagavlm_plugin.agent_api.NavAgent` (TagaVLM by
default) behind DUET's agent contract (``../shared/docs/DESIGN.md`` §3, "DUET agent contract").

Inside DUET's ``map_nav_src/r2r/main_nav.py`` one line changes (README "Inside DUET, inside MapGPT, and
comparing runs")::

    from harness_adapters.duet import TagaVLMDuetAgent as GMapNavAgent   # was: from r2r.agent import GMapNavAgent

and DUET's usual evaluation runs with our options on its command line: ``--tagavlm_config YAML``
(TagaVLM's eval config or agent config), ``--tagavlm_set key=value ...`` (overrides of its agent
options) and ``--tagavlm_agent NAME`` (any agent of the built-in registry: ``tagavlm`` (default),
``shortest``, ``random``, ``stop``). DUET's and MapGPT's ``parse_args`` use ``parse_known_args``,
which drops flags they do not declare, so the adapter reads each of these options from ``args``
when the harness's parser declares it and from the command line (``sys.argv``) otherwise.

DUET's ``build_dataset`` calls ``AutoTokenizer.from_pretrained('bert-base-uncased')``
(``models/vlnbert_init.py`` ``get_tokenizer``) before any agent exists and never uses the result; offline,
put a ``bert-base-uncased`` tokenizer folder in the directory DUET runs from (``map_nav_src/``), or
run with ``HF_HUB_OFFLINE=1`` on a Hugging Face cache that holds it (README).

``main_nav`` builds the agent once, with the *train* env, and then assigns ``agent.env`` per split.
An agent built by name from the registry therefore gets a live view of the adapter's env
(:class:`CurrentEnv`): every lookup in ``env.shortest_paths`` (or any other mapping or method of
the env) reads the env the adapter holds at that moment, so ``--tagavlm_agent shortest`` walks
``val_unseen`` with ``val_unseen``'s paths. ``agent=`` may likewise be a callable
``agent(current_env) -> NavAgent``.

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
import argparse
import logging
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Sequence, Union

from harness_adapters.builtin.candidates import view_elevation, view_heading
from harness_adapters.registry import AdapterInfo
from tagavlm_plugin.agent_api import PRIVILEGED_KEYS, Action, Episode, NavAgent
from tagavlm_plugin.config_utils import ConfigError, apply_overrides, read_yaml
from tagavlm_plugin.constants import MAX_DECISIONS

logger = logging.getLogger(__name__)

TAGAVLM_CONFIG_ARG = "tagavlm_config"
"""``args`` attribute holding the YAML that configures TagaVLM (an eval config or an agent config)."""
TAGAVLM_OVERRIDES_ARG = "tagavlm_set"
"""``args`` attribute holding ``key=value`` overrides applied to that YAML's agent options."""
TAGAVLM_AGENT_ARG = "tagavlm_agent"
"""``args`` attribute naming the registry agent to run (``tagavlm``, ``shortest``, ``random``, ``stop``)."""
DEFAULT_AGENT = "tagavlm"
MAX_ACTION_LEN_ARG = "max_action_len"
"""DUET's decision-budget argument."""
SEED_ARG = "seed"
"""DUET's and MapGPT's ``--seed``: the seed of a stochastic baseline unless ``agent_options.seed`` is set."""
AGENT_OPTIONS_SECTION = "agent_options"

AgentSpec = Union[NavAgent, Callable[[Any], NavAgent], None]
"""What ``agent=`` accepts: a NavAgent, a callable ``(current_env) -> NavAgent``, or ``None`` (by name)."""


def tagavlm_options_parser() -> argparse.ArgumentParser:
    """The adapter's own options, as they are written on DUET's or MapGPT's command line."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument(f"--{TAGAVLM_CONFIG_ARG}", default=None,
                        help="YAML configuring the agent (eval config: its agent_options; or a bare options mapping)")
    parser.add_argument(f"--{TAGAVLM_OVERRIDES_ARG}", nargs="+", action="extend", default=None, metavar="KEY=VALUE",
                        help="overrides of the agent options, e.g. decode=generate")
    parser.add_argument(f"--{TAGAVLM_AGENT_ARG}", default=None, metavar="NAME",
                        help=f"registry agent to run (default {DEFAULT_AGENT})")
    return parser


def tagavlm_options(args: Any, argv: Sequence[str] | None = None) -> SimpleNamespace:
    """``tagavlm_config``, ``tagavlm_set`` and ``tagavlm_agent`` for this run.

    Each comes from ``args`` when the harness's parser declares it (the attribute exists), else
    from ``argv`` (default ``sys.argv[1:]``): DUET's and MapGPT's parsers drop unknown flags.
    """
    parsed = None
    values = {}
    for name in (TAGAVLM_CONFIG_ARG, TAGAVLM_OVERRIDES_ARG, TAGAVLM_AGENT_ARG):
        if hasattr(args, name):
            values[name] = getattr(args, name)
            continue
        if parsed is None:
            parsed, _ = tagavlm_options_parser().parse_known_args(sys.argv[1:] if argv is None else list(argv))
        values[name] = getattr(parsed, name)
    values[TAGAVLM_OVERRIDES_ARG] = list(values[TAGAVLM_OVERRIDES_ARG] or [])
    values[TAGAVLM_AGENT_ARG] = values[TAGAVLM_AGENT_ARG] or DEFAULT_AGENT
    return SimpleNamespace(**values)


class _CurrentMapping(Mapping):
    """A mapping attribute of whichever env ``holder.env`` is at each lookup."""

    def __init__(self, holder: Any, name: str) -> None:
        self._holder = holder
        self._name = name

    def _target(self) -> Mapping:
        return getattr(self._holder.env, self._name)

    def __getitem__(self, key: Any) -> Any:
        try:
            return self._target()[key]
        except KeyError:
            raise KeyError(f"{key!r} is not in env.{self._name} of the current env "
                           f"({getattr(self._holder.env, 'name', type(self._holder.env).__name__)})") from None

    def __iter__(self) -> Iterator:
        return iter(self._target())

    def __len__(self) -> int:
        return len(self._target())


class CurrentEnv:
    """A live view of ``holder.env`` for agents built before the harness swaps envs.

    A mapping attribute (``shortest_paths``, ``shortest_distances``, ``graphs``, ...) comes back
    as a mapping that reads the current env at every lookup, a method as a function that calls the
    current env's method; anything else is the current env's value at the time it is read.
    """

    def __init__(self, holder: Any) -> None:
        self._holder = holder

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._holder.env, name)
        if isinstance(value, Mapping):
            return _CurrentMapping(self._holder, name)
        if callable(value):
            return lambda *args, **kwargs: getattr(self._holder.env, name)(*args, **kwargs)
        return value


def _agent_options(options: SimpleNamespace) -> dict:
    """``agent_options`` of a registry agent: the YAML's section (or the bare YAML), then ``--tagavlm_set``."""
    path = getattr(options, TAGAVLM_CONFIG_ARG)
    data = read_yaml(path) if path else {}
    if AGENT_OPTIONS_SECTION in data:
        data = data[AGENT_OPTIONS_SECTION]
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: {AGENT_OPTIONS_SECTION} must be a mapping")
    return apply_overrides(dict(data), getattr(options, TAGAVLM_OVERRIDES_ARG))


def build_agent_from_args(args: Any, env: Any, argv: Sequence[str] | None = None) -> NavAgent:
    """The NavAgent named by ``--tagavlm_agent`` (default TagaVLM), built on ``env``.

    ``tagavlm`` is configured by ``--tagavlm_config`` (required) and ``--tagavlm_set``; any other
    registry agent takes its ``agent_options`` from the same YAML (if given) and overrides, and
    its seed from ``agent_options.seed`` or the harness's ``args.seed``.
    """
    from harness_adapters.builtin.agents import available_agents, build_agent

    options = tagavlm_options(args, argv)
    name = getattr(options, TAGAVLM_AGENT_ARG)
    if name not in available_agents():
        raise ConfigError(f"--{TAGAVLM_AGENT_ARG}: unknown agent {name!r} (available: {', '.join(available_agents())})")
    if name == DEFAULT_AGENT:
        return build_tagavlm_from_args(options)
    eval_config = SimpleNamespace(agent=name, agent_options=_agent_options(options),
                                  seed=int(getattr(args, SEED_ARG, None) or 0))
    return build_agent(name, eval_config, env)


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


def option_index(ob: dict, action: Action) -> int:
    """MapGPT's ``a_t`` of one decision: 0 = stop, ``k`` = the ``k``-th candidate (1-based) of ``ob``.

    A global action of several hops is recorded by its first hop, the candidate it leaves through.
    """
    if action.stop:
        return 0
    return [c["viewpointId"] for c in ob["candidate"]].index(action.path[0]) + 1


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
    ``agent`` is a NavAgent, a callable ``(current_env) -> NavAgent``, or ``None``: the agent named
    by ``--tagavlm_agent`` (TagaVLM by default). A callable and a named agent see
    :class:`CurrentEnv`, so they keep working when the harness assigns ``agent.env`` per split.
    """

    def __init__(self, args: Any, env: Any, rank: int = 0, agent: AgentSpec = None) -> None:
        self.args = args
        self.env = env
        self.rank = rank
        self.current_env = CurrentEnv(self)
        if agent is None:
            agent = build_agent_from_args(args, self.current_env)
        elif not isinstance(agent, NavAgent) and callable(agent):
            agent = agent(self.current_env)
        if not isinstance(agent, NavAgent):
            raise TypeError(f"agent= must be a NavAgent or a callable returning one, got {type(agent).__name__}")
        self.agent = agent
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
        return self._run_batch(self.env.reset())

    def _run_batch(self, obs: list[dict]) -> list[dict[str, Any]]:
        """Drive the agent from the first observations ``obs`` of a fresh batch; one trajectory each.

        A trajectory holds ``instr_id``, ``path`` (DUET's nested format), ``details`` (the agent's
        scores per decision) and ``a_t`` (MapGPT's per-decision option, see :func:`option_index`).
        """
        privileged = bool(getattr(self.agent, "requires_privileged", False))
        states = [
            _EpisodeState(scan=ob["scan"], trajectory={"instr_id": ob["instr_id"], "path": [[ob["viewpoint"]]],
                                                      "details": {"scores": []}, "a_t": {}})
            for ob in obs
        ]
        self.agent.reset_batch([episode_from_observation(ob) for ob in obs])
        for t in range(self.max_decisions):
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
                if not action.stop:
                    st.check_path(obs[i]["viewpoint"], action.path, self.agent.name)
                st.trajectory["a_t"][t] = option_index(obs[i], action)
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
        """Move every ``(batch index, action)`` of ``movers`` (paths already checked to follow observed
        edges) in the simulator, record the path in ``states[i].trajectory``, and return fresh
        observations for the whole batch."""


class TagaVLMDuetAgent(HarnessNavAgent):
    """DUET's agent contract: ``TagaVLMDuetAgent(args, env, rank=0)``; ``test()``, ``rollout()``, ``get_results()``.

    ``agent`` defaults to the agent named by ``--tagavlm_agent`` (TagaVLM, built from
    ``--tagavlm_config``); pass a NavAgent, or a callable ``(current_env) -> NavAgent``, to run
    another one inside DUET instead. Works for any ``env.batch_size``.
    """

    def _execute(self, obs: list[dict], movers: list[tuple[int, Action]],
                 states: list[_EpisodeState]) -> list[dict]:
        """Teleport each mover to its target, facing as DUET does, and return fresh observations."""
        sims = self.env.env.sims
        for i, action in movers:
            st = states[i]
            start = obs[i]["viewpoint"]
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
        raise ValueError(f"{TAGAVLM_CONFIG_ARG} is not set: pass --{TAGAVLM_CONFIG_ARG} YAML on the harness's command "
                         f"line (e.g. eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml), --{TAGAVLM_AGENT_ARG} NAME for "
                         f"another registry agent, or agent=")
    from tagavlm_plugin.agent import TagaVLMAgent, load_agent_config

    config = load_agent_config(path, list(getattr(args, TAGAVLM_OVERRIDES_ARG, None) or []))
    return TagaVLMAgent.from_config(config)


ADAPTER = AdapterInfo(
    name="duet",
    description="DUET drop-in: TagaVLMDuetAgent(args, env, rank=0) wraps any NavAgent (TagaVLM or "
                "--tagavlm_agent NAME); teleporting moves",
    agent_factory=f"{__name__}:TagaVLMDuetAgent",
)
"""Entry point of group ``tagavlm.harness_adapters`` (``setup.py``); the factory is the agent class."""
