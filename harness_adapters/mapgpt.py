"""Drop-in agent for a MapGPT checkout: any NavAgent (TagaVLM by default) behind MapGPT's agent
contract, moving the simulator the way MapGPT does.

Inside MapGPT's ``vln/main_gpt.py`` one line changes (README "Inside DUET, inside MapGPT, and comparing runs")::

    from harness_adapters.mapgpt import TagaVLMMapGPTAgent as GPTNavAgent   # was: from vln.gpt_agent import ...

and MapGPT's usual run takes our options on its command line (``--tagavlm_config``,
``--tagavlm_set``, ``--tagavlm_agent``; read as in :mod:`harness_adapters.harness_agent`).

MapGPT's ``main_gpt.valid`` calls ``agent.test(args=args)`` and then only ``agent.get_results()``:
its own ``default_gpu = None`` switches off the rest, so the metrics and files of a MapGPT run all
come from ``BaseAgent.test`` (``vln/agent_base.py``), which its GPT agent inherits. This adapter's
:meth:`TagaVLMMapGPTAgent.test` does the same work in the same order: reset the epoch (shuffled
when ``iters`` is given), roll out until the env repeats an instruction (``rollout`` returns
``[None]`` when the batch's first instruction already has a result), and after each batch
evaluate the latest case with ``env.eval_metrics([pred], args.dataset)``, print
``Current case  -  nav_error: 1.23 ...``, add ``scan``, ``gt_traj`` (``env.gt_trajs``) and
``evaluation`` to it and, with ``--save_pred``, write it to ``{pred_dir}/case_InstrID_{instr_id}.json``;
finally evaluate all cases and append ``All cases  -  ...`` to ``{log_dir}/valid.txt`` (printed too).
Each result has MapGPT's keys ``instr_id``, ``trajectory``, ``a_t`` (+ ``details`` with
``--detailed_output``); ``a_t`` maps each decision ``t`` to MapGPT's option: 0 = stop, ``k`` = the
``k``-th candidate of that decision's observation (a multi-hop global action by its first hop).
At batch size 1 (MapGPT's only setting) this is MapGPT's behaviour exactly; at larger batches
every trajectory of a batch is evaluated and saved as a case.

MapGPT's simulator is not teleported: each hop rotates the camera to the discrete view
(``pointId``) in which the next viewpoint is listed, elevation first (``makeAction([0], [0], [±1])``)
then heading, turning the short way round (``makeAction([0], [±1], [0])``), and then steps with
``makeAction([idx], [0], [0])``, ``idx`` being the viewpoint's position in the simulator's
navigable list at that view. MatterSim's signature is ``makeAction(index, heading, elevation)``.
A global action of several hops is executed hop by hop, refreshing the observation after each, so
every hop is a real simulator move from where the agent stands.
"""
from __future__ import annotations

import json
import os
from typing import Any

from harness_adapters.harness_agent import HarnessNavAgent
from harness_adapters.loop import EpisodeRecord
from harness_adapters.registry import AdapterInfo
from tagavlm_plugin.agent_api import Action
from tagavlm_plugin.constants import VIEWS_PER_ROW

CASE_FILE = "case_InstrID_{instr_id}.json"
"""MapGPT's per-case prediction file in ``args.pred_dir`` (written with ``--save_pred``)."""
RECORD_FILE = "valid.txt"
"""MapGPT's record file in ``args.log_dir``; the all-cases metrics line is appended to it."""
CURRENT_CASE_PREFIX = "Current case  -"
ALL_CASES_PREFIX = "All cases  -"
METRIC_FORMAT = "  %s: %.2f"
"""How MapGPT prints one metric after a prefix (two spaces, two decimals)."""
DEFAULT_DATASET = "r2r"
"""MapGPT's ``--dataset`` default; ``env.eval_metrics`` receives it as its second argument."""
_JSON_STYLE = {"sort_keys": True, "indent": 4, "separators": (",", ": ")}
"""MapGPT's ``json.dump`` options for prediction files."""

_TURN_RIGHT = ([0], [1], [0])
_TURN_LEFT = ([0], [-1], [0])
_LOOK_UP = ([0], [0], [1])
_LOOK_DOWN = ([0], [0], [-1])


def _metrics_line(prefix: str, score_summary: dict[str, float]) -> str:
    return prefix + "".join(METRIC_FORMAT % (metric, val) for metric, val in score_summary.items())


def _required_arg(args: Any, name: str) -> Any:
    value = getattr(args, name, None)
    if value is None:
        raise ValueError(f"args.{name} is not set: MapGPT's parse_args derives it from --output_dir")
    return value


class TagaVLMMapGPTAgent(HarnessNavAgent):
    """MapGPT's agent contract (``test(args=...)``, ``rollout``, ``get_results``) with rotate-then-move actions.

    MapGPT runs at batch size 1; this adapter also handles larger batches (each element moved in turn).
    """

    _fresh_obs: list[dict] | None = None

    def test(self, iters: int | None = None, args: Any = None, **kwargs: Any) -> None:
        """MapGPT's ``BaseAgent.test``: run the split, evaluate and print each case, save the cases
        (``--save_pred``) and append the all-cases metrics to ``{log_dir}/valid.txt``.

        ``args`` defaults to the ``args`` the agent was built with; ``kwargs`` go to ``rollout``.
        """
        args = self.args if args is None else args
        detailed = bool(getattr(args, "detailed_output", False))
        dataset = getattr(args, "dataset", None) or DEFAULT_DATASET
        save_pred = bool(getattr(args, "save_pred", False))
        record_file = os.path.join(_required_arg(args, "log_dir"), RECORD_FILE)
        pred_dir = _required_arg(args, "pred_dir") if save_pred else None
        self.env.reset_epoch(shuffle=iters is not None)
        self.results = {}
        looped = False
        while True:
            new_cases = []
            for traj in self.rollout(**kwargs):
                if traj is None:
                    looped = True
                else:
                    self.results[traj["instr_id"]] = traj
                    new_cases.append(traj["instr_id"])
            if looped:
                break
            for instr_id in dict.fromkeys(new_cases):
                self._record_case(self._result(instr_id, detailed), dataset, pred_dir)
        score_summary, _ = self.env.eval_metrics(self.get_results(detailed_output=detailed), dataset)
        line = _metrics_line(ALL_CASES_PREFIX, score_summary) + "\n"
        print(line)
        with open(record_file, "a", encoding="utf-8") as out:
            out.write(line + "\n")

    def _record_case(self, pred: dict[str, Any], dataset: str, pred_dir: str | None) -> None:
        """Evaluate one case alone, print its metrics, attach them, and save it when ``pred_dir`` is set."""
        score_summary, current_metrics = self.env.eval_metrics([pred], dataset)
        print(_metrics_line(CURRENT_CASE_PREFIX, score_summary))
        scan, gt_traj = self.env.gt_trajs[pred["instr_id"]]
        case = dict(pred, scan=scan, gt_traj=gt_traj, evaluation=current_metrics)
        if pred_dir is not None:
            with open(os.path.join(pred_dir, CASE_FILE.format(instr_id=pred["instr_id"])), "w",
                      encoding="utf-8") as out:
                json.dump(case, out, **_JSON_STYLE)

    def get_results(self, detailed_output: bool = False) -> list[dict[str, Any]]:
        """MapGPT's results: ``[{'instr_id', 'trajectory', 'a_t'}]`` (+ ``details`` when asked)."""
        return [self._result(instr_id, detailed_output) for instr_id in self.results]

    def _result(self, instr_id: str, detailed_output: bool) -> dict[str, Any]:
        traj = self.results[instr_id]
        item = {"instr_id": instr_id, "trajectory": traj["path"], "a_t": traj["a_t"]}
        if detailed_output:
            item["details"] = traj["details"]
        return item

    def rollout(self, train_ml: Any = None, train_rl: bool = False, reset: bool = True) -> list[dict | None]:
        """MapGPT's signature and loop signal: ``[None]`` when the batch's first instruction is done."""
        if train_ml is not None or train_rl:
            raise ValueError("TagaVLMMapGPTAgent evaluates only: train_ml/train_rl must be unset")
        if not reset:
            raise ValueError("TagaVLMMapGPTAgent.rollout(reset=False) is not supported: each batch starts fresh")
        obs = self.env.reset()
        if obs[0]["instr_id"] in self.results:
            return [None]
        return self._run_batch(obs)

    def evaluate(self) -> tuple[dict[str, float], Any]:
        """``test()`` then MapGPT's ``env.eval_metrics(preds, args.dataset)`` on all results."""
        self.test()
        return self.env.eval_metrics(self.get_results(), getattr(self.args, "dataset", None) or DEFAULT_DATASET)

    def move(self, i: int, ob: dict, action: Action, record: EpisodeRecord) -> None:
        """Rotate and step hop by hop, reading the observation afresh after each hop."""
        for hop in action.path:
            self._step_to(i, ob, hop)
            self._fresh_obs = self.env._get_obs()
            ob = self._fresh_obs[i]

    def observe(self, active: list[int]) -> list[dict]:
        """The observations read after the last hop (MapGPT reads them once per hop, not again)."""
        obs, self._fresh_obs = self._fresh_obs, None
        if obs is None:
            obs = self.env._get_obs()
        return [obs[k] for k in active]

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
    description="MapGPT drop-in: TagaVLMMapGPTAgent(args, env) with MapGPT's test(args=)/results contract; "
                "rotate-then-move actions",
    agent_factory=f"{__name__}:TagaVLMMapGPTAgent",
)
"""Entry point of group ``tagavlm.harness_adapters`` (``setup.py``); the factory is the agent class."""
