"""What DUET and MapGPT share: the harness-side agent object built from the harness's ``args``.

Both harnesses build their agent as ``Agent(args, env, rank)`` and call ``test()`` /
``rollout()`` / ``get_results()`` on it; :class:`HarnessNavAgent` is that object around any
:class:`~tagavlm_plugin.agent_api.NavAgent`, and the :class:`~harness_adapters.loop.Harness` of the
one episode loop for an env with DUET's surface. ``duet.TagaVLMDuetAgent`` and
``mapgpt.TagaVLMMapGPTAgent`` add only their harness's contract (how a move is made, what ``test``
reports).

Our options on either harness's command line: ``--tagavlm_config YAML`` (TagaVLM's eval config or
agent config), ``--tagavlm_set key=value ...`` (overrides of its agent options) and
``--tagavlm_agent NAME`` (any agent of the built-in registry: ``tagavlm`` (default), ``shortest``,
``random``, ``stop``). DUET's and MapGPT's ``parse_args`` use ``parse_known_args``, which drops flags
they do not declare, so each option is read from ``args`` when the harness's parser declares it and
from the command line (``sys.argv``) otherwise (:func:`tagavlm_options`).

Grounding tasks (DUET's ``reverie/main_nav_obj.py``): an observation with DUET's ``obj_ids`` (the
objects visible from the viewpoint) gets ``obj_sightings`` (``{obj_id: [[view_index, [x, y, w, h]],
...]}``) read from REVERIE's ``BBoxes.json`` (``--tagavlm_boxes FILE``, else DUET's
``{args.anno_dir}/BBoxes.json``), so the typed ``Observation.objects`` exist; each result then carries
DUET's ``pred_objid`` (the agent's object id, a string, or ``None``: DUET's eval compares
``str(pred_objid) == str(gt_objid)``, so ``None`` never grounds).

DUET's ``main_nav`` builds the agent once, with the *train* env, and then assigns ``agent.env`` per
split. An agent built by name from the registry therefore gets a live view of the adapter's env
(:class:`CurrentEnv`): every lookup in ``env.shortest_paths`` (or any other mapping or method of the
env) reads the env the adapter holds at that moment, so ``--tagavlm_agent shortest`` walks
``val_unseen`` with ``val_unseen``'s paths. ``agent=`` may likewise be a callable
``agent(current_env) -> NavAgent``.
"""
from __future__ import annotations

import abc
import argparse
import logging
import sys
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Sequence, Union

from tagavlm_plugin.agent_api import Action, Episode, NavAgent
from tagavlm_plugin.config_utils import ConfigError, read_agent_options
from tagavlm_plugin.constants import MAX_DECISIONS
from tagavlm_plugin.errors import DataFileError

from .loop import EpisodeRecord, Harness, run_batch

logger = logging.getLogger(__name__)

TAGAVLM_CONFIG_ARG = "tagavlm_config"
"""``args`` attribute holding the YAML that configures TagaVLM (an eval config or an agent config)."""
TAGAVLM_OVERRIDES_ARG = "tagavlm_set"
"""``args`` attribute holding ``key=value`` overrides applied to that YAML's agent options."""
TAGAVLM_AGENT_ARG = "tagavlm_agent"
"""``args`` attribute naming the registry agent to run (``tagavlm``, ``shortest``, ``random``, ``stop``)."""
TAGAVLM_BOXES_ARG = "tagavlm_boxes"
"""``args`` attribute holding REVERIE's ``BBoxes.json`` (default: ``{args.anno_dir}/BBoxes.json``, as DUET)."""
ANNO_DIR_ARG = "anno_dir"
"""DUET's annotation folder (``{root_dir}/REVERIE/annotations``, ``reverie/parser.py``), which holds ``BBoxes.json``."""
OBJ_IDS_KEY = "obj_ids"
"""DUET's REVERIE observation key: ids of the objects visible from the viewpoint."""
OBJ_SIGHTINGS_KEY = "obj_sightings"
"""Ours: ``{obj_id: [[view_index, [x, y, w, h]], ...]}`` for the ``obj_ids`` (boxes in 640 x 480 view pixels)."""
GT_OBJ_ID_KEY, GT_END_VPS_KEY = "gt_obj_id", "gt_end_vps"
"""DUET's privileged REVERIE keys: the target object (``None`` on the test split) and its viewpoints."""
PRED_OBJID_KEY = "pred_objid"
"""DUET's REVERIE result key (``reverie/agent_base.py`` ``get_results``; read by ``eval_metrics``)."""
DEFAULT_AGENT = "tagavlm"
MAX_ACTION_LEN_ARG = "max_action_len"
"""DUET's decision-budget argument."""
SEED_ARG = "seed"
"""DUET's and MapGPT's ``--seed``: the seed of a stochastic baseline unless ``agent_options.seed`` is set."""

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
    parser.add_argument(f"--{TAGAVLM_BOXES_ARG}", default=None, metavar="FILE",
                        help=f"REVERIE's BBoxes.json (default: {{args.{ANNO_DIR_ARG}}}/BBoxes.json, as DUET)")
    return parser


def tagavlm_options(args: Any, argv: Sequence[str] | None = None) -> SimpleNamespace:
    """``tagavlm_config``, ``tagavlm_set``, ``tagavlm_agent`` and ``tagavlm_boxes`` for this run.

    Each comes from ``args`` when the harness's parser declares it (the attribute exists), else
    from ``argv`` (default ``sys.argv[1:]``): DUET's and MapGPT's parsers drop unknown flags.
    """
    parsed = None
    values = {}
    for name in (TAGAVLM_CONFIG_ARG, TAGAVLM_OVERRIDES_ARG, TAGAVLM_AGENT_ARG, TAGAVLM_BOXES_ARG):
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
    agent_options = read_agent_options(getattr(options, TAGAVLM_CONFIG_ARG), getattr(options, TAGAVLM_OVERRIDES_ARG))
    eval_config = SimpleNamespace(agent=name, agent_options=agent_options,
                                  seed=int(getattr(args, SEED_ARG, None) or 0))
    return build_agent(name, eval_config, env)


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


class HarnessNavAgent(Harness):
    """DUET-style evaluation entry points around a :class:`NavAgent`; subclasses define how a move is made.

    The episode loop is :func:`harness_adapters.loop.run_batch`; this class is its :class:`Harness`
    for an env with DUET's surface (``reset()``, ``_get_obs()``, ``env.sims``). Holds no harness
    imports, so it also runs on the built-in harness's DUET-compatible env.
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
        self._object_boxes: Any = None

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
        """``[{'instr_id', 'trajectory': [[start_vp], [vps of decision 1], ...]}]`` for ``env.eval_metrics``;
        on a grounding task (REVERIE) also DUET's ``pred_objid`` (an object id string, or ``None``)."""
        out = []
        for instr_id, traj in self.results.items():
            item = {"instr_id": instr_id, "trajectory": traj["path"]}
            if PRED_OBJID_KEY in traj:
                item[PRED_OBJID_KEY] = traj[PRED_OBJID_KEY]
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
        scores per decision) and ``a_t`` (MapGPT's per-decision option, see
        :attr:`~harness_adapters.loop.EpisodeRecord.options`).
        """
        obs = [self.with_object_sightings(ob) for ob in obs]
        grounding = [OBJ_IDS_KEY in ob for ob in obs]
        self._first_obs = obs
        records = run_batch(self, self.agent, self.max_decisions)
        out = []
        for record, grounds in zip(records, grounding):
            scores = [{k: float(v) for k, v in s.items()} for s in record.scores if s is not None]
            traj = {"instr_id": record.instr_id, "path": record.trajectory, "details": {"scores": scores},
                    "a_t": record.options}
            if grounds:
                traj[PRED_OBJID_KEY] = record.pred_obj_id
            out.append(traj)
        return out

    # --- REVERIE's objects ----------------------------------------------------------------------

    def boxes_file(self) -> Path:
        """REVERIE's ``BBoxes.json``: ``--tagavlm_boxes``, else ``{args.anno_dir}/BBoxes.json`` (DUET's)."""
        from harness_adapters.datasets.reverie import BBOXES_FILE

        explicit = getattr(tagavlm_options(self.args), TAGAVLM_BOXES_ARG)
        if explicit:
            return Path(explicit)
        anno_dir = getattr(self.args, ANNO_DIR_ARG, None)
        if not anno_dir:
            raise ConfigError(f"the env's observations carry {OBJ_IDS_KEY!r} (a REVERIE env) but there is no "
                              f"args.{ANNO_DIR_ARG} to find {BBOXES_FILE} in: pass --{TAGAVLM_BOXES_ARG} "
                              f"/path/to/{BBOXES_FILE}")
        return Path(anno_dir) / BBOXES_FILE

    def object_boxes(self) -> Any:
        """The boxes file's :class:`~harness_adapters.datasets.reverie.ObjectBoxes`, read (and validated) once."""
        if self._object_boxes is None:
            from harness_adapters.datasets.reverie import load_object_boxes

            path = self.boxes_file()
            if not path.is_file():
                where = (f"--{TAGAVLM_BOXES_ARG}" if getattr(tagavlm_options(self.args), TAGAVLM_BOXES_ARG) else
                         f"args.{ANNO_DIR_ARG}, as DUET's main_nav_obj reads it; or pass --{TAGAVLM_BOXES_ARG} FILE")
                raise ConfigError(f"REVERIE object boxes not found: {path} (from {where})")
            self._object_boxes = load_object_boxes(path)
        return self._object_boxes

    def with_object_sightings(self, ob: Any) -> Any:
        """``ob`` with ``obj_sightings`` for its ``obj_ids`` (a copy; ``ob`` itself when it has no
        ``obj_ids`` or already has sightings). The ids become strings, as ``BBoxes.json`` keys them; an id
        the boxes do not show from that viewpoint is a :class:`DataFileError` naming the file and the id.

        DUET's test split marks "no target" with ``gt_obj_id`` None and ``gt_end_vps`` ``[]``; both are
        dropped, as the built-in env has neither there (an oracle then finds no goal list to walk to, and
        stops at the start as it does on R2R's test split, instead of refusing an empty one)."""
        if not isinstance(ob, Mapping) or OBJ_IDS_KEY not in ob or OBJ_SIGHTINGS_KEY in ob:
            return ob
        if ob.get(GT_OBJ_ID_KEY, 0) is None:
            ob = {k: v for k, v in ob.items() if k not in (GT_OBJ_ID_KEY, GT_END_VPS_KEY)}
        boxes = self.object_boxes()
        visible = boxes.visible(ob["scan"], ob["viewpoint"])
        ids = [_object_id(x) for x in ob[OBJ_IDS_KEY]]
        sightings = {}
        for obj_id in ids:
            obj = visible.get(obj_id)
            if obj is None:
                raise DataFileError(
                    f"{boxes.source}: object {obj_id} of observation {ob.get('instr_id', '?')} (scan {ob['scan']}, "
                    f"viewpoint {ob['viewpoint']}) is not visible there in the boxes file "
                    f"(visible: {', '.join(visible) or 'none'})")
            sightings[obj_id] = [[s.view_index, list(s.box)] for s in obj.sightings]
        return {**ob, OBJ_IDS_KEY: ids, OBJ_SIGHTINGS_KEY: sightings}

    # --- the loop's Harness -------------------------------------------------------------------

    def start(self) -> tuple[list[Episode], list[dict]]:
        obs, self._first_obs = self._first_obs, []
        return [episode_from_observation(ob) for ob in obs], obs

    def observe(self, active: Sequence[int]) -> list[dict]:
        obs = self.env._get_obs()
        return [self.with_object_sightings(obs[i]) for i in active]

    @abc.abstractmethod
    def move(self, i: int, ob: dict, action: Action, record: EpisodeRecord) -> None:
        """Move batch element ``i`` along ``action.path`` (every hop an observed edge) in the simulator."""


def _object_id(value: Any) -> str:
    """An object id as ``BBoxes.json`` keys it: DUET's feature files may hold ints or bytes."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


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

    from .camera_poses import open_image_store

    config = load_agent_config(path, list(getattr(args, TAGAVLM_OVERRIDES_ARG, None) or []))
    return TagaVLMAgent.from_config(config, store_opener=open_image_store)


