"""A replica of MapGPT's evaluation control flow, written from its documented behaviour (own code).

MapGPT (``vln/main_gpt.py``, ``vln/agent_base.py``, ``vln/env.py``, ``vln/parser.py``):

- ``parse_args`` reads its flags with ``parse_known_args`` (unknown flags are dropped) and derives
  ``log_dir = {output_dir}/logs`` and ``pred_dir = {output_dir}/preds``, creating both.
- ``main_gpt.valid`` builds the agent once (``GPTNavAgent(args, env, rank=0)``); per env it skips
  the split when ``{pred_dir}/{submit|detail}_{split}.json`` exists, sets ``agent.logs`` and
  ``agent.env``, calls ``agent.test(args=args)`` and ``agent.get_results(detailed_output=...)``;
  its ``default_gpu = None`` switches off everything else, so nothing more is printed or saved.
- ``BaseAgent.test`` (inherited by MapGPT's GPT agent) loops ``rollout()`` until it returns
  ``[None]``, evaluates and prints the latest case after each batch, saves it with ``--save_pred``
  and appends the all-cases line to ``{log_dir}/valid.txt``. :class:`ReplicaBaseAgent` replays that.
- ``R2RNavBatch``: ``gt_trajs`` (instructions with a path of more than one viewpoint), a reshuffle
  of the data when a batch wraps around, ``eval_metrics(preds, dataset)`` printing
  ``eval N predictions`` and returning MapGPT's seven averages and the per-episode lists.

:class:`ReplicaGPTAgent` is MapGPT's GPT agent with the language model replaced by a NavAgent
that moves one hop per decision: its ``rollout`` records ``a_t`` and the path as MapGPT's does
and turns the camera as MapGPT's ``make_equiv_action`` does (tilt, then turn right until the view).
"""
from __future__ import annotations

import json
import os
import random
from collections import defaultdict
from types import SimpleNamespace
from typing import Any

import numpy as np

from harness_adapters.builtin.metrics import episode_metrics
from tagavlm_plugin.agent_api import Episode, NavAgent
from tagavlm_plugin.constants import VIEWS_PER_ROW
from tests.adapters.fake_duet_env import FakeDuetEnv

CASE_PREFIX = "case_InstrID_"


def mapgpt_args(output_dir: str, **values: Any) -> SimpleNamespace:
    """MapGPT's ``parse_args()`` result (its defaults, ``values`` overriding), with its folders made."""
    args = SimpleNamespace(dataset="r2r", output_dir=str(output_dir), seed=0, max_action_len=15, batch_size=1,
                           test=False, submit=False, detailed_output=False, save_pred=False, llm="",
                           response_format="str", img_root=None, split="MapGPT_72_scenes_processed", start=0,
                           end=None, stop_after=3, max_tokens=1000)
    for key, value in values.items():
        setattr(args, key, value)
    for name, sub in (("ckpt_dir", "ckpts"), ("log_dir", "logs"), ("pred_dir", "preds"), ("vis_dir", "vis")):
        setattr(args, name, os.path.join(args.output_dir, sub))
        os.makedirs(getattr(args, name), exist_ok=True)
    return args


class FakeMapGPTEnv(FakeDuetEnv):
    """MapGPT's ``R2RNavBatch`` on the fake world: image paths in candidates, ``gt_trajs``, its metrics."""

    def __init__(self, n_episodes: int = 6, name: str = "val_unseen", seed: int = 0, batch_size: int = 1,
                 img_root: str = "/images", scan_prefix: str = "scan", strip_privileged: bool = False) -> None:
        super().__init__(batch_size=batch_size, n_episodes=n_episodes, seed=seed, img_root=img_root,
                         scan_prefix=scan_prefix, name=name, strip_privileged=strip_privileged)
        self.original_data = list(self.data)
        """The instructions in annotation order (``data`` is reshuffled when a batch wraps around)."""
        self.gt_trajs = {x["instr_id"]: (x["scan"], x["path"]) for x in self.data if len(x["path"]) > 1}
        self.rng = random.Random(seed)
        self.eval_calls: list[tuple[int, Any]] = []

    def reset_epoch(self, shuffle: bool = False) -> None:
        if shuffle:
            self.rng.shuffle(self.data)
        self.ix = 0

    def _next_minibatch(self) -> None:
        batch = self.data[self.ix:self.ix + self.batch_size]
        if len(batch) < self.batch_size:
            self.rng.shuffle(self.data)
            self.ix = self.batch_size - len(batch)
            batch = batch + self.data[:self.ix]
        else:
            self.ix += self.batch_size
        self.batch = batch

    def eval_metrics(self, preds: list[dict], dataset: Any) -> tuple[dict[str, float], dict[str, list]]:
        print("eval %d predictions" % len(preds))
        self.eval_calls.append((len(preds), dataset))
        metrics: dict[str, list] = defaultdict(list)
        for item in preds:
            scan, gt_traj = self.gt_trajs[item["instr_id"]]
            scores = episode_metrics(self.shortest_distances[scan], item["trajectory"], gt_traj)
            for key, value in scores.items():
                metrics[key].append(value)
            metrics["instr_id"].append(item["instr_id"])
        avg = {
            "steps": np.mean(metrics["trajectory_steps"]), "lengths": np.mean(metrics["trajectory_lengths"]),
            "nav_error": np.mean(metrics["nav_error"]), "oracle_error": np.mean(metrics["oracle_error"]),
            "sr": np.mean(metrics["success"]) * 100, "oracle_sr": np.mean(metrics["oracle_success"]) * 100,
            "spl": np.mean(metrics["spl"]) * 100,
        }
        return avg, metrics


def write_to_record_file(data: str, file_path: str) -> None:
    """MapGPT's ``utils.logger.write_to_record_file``: print, then append with a newline."""
    print(data)
    with open(file_path, "a") as out:
        out.write(data + "\n")


class ReplicaBaseAgent:
    """MapGPT's ``BaseAgent``: ``get_results`` with ``a_t`` and the evaluating ``test(args=...)``."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.results: dict[str, dict] = {}

    def get_results(self, detailed_output: bool = False) -> list[dict]:
        output = []
        for k, v in self.results.items():
            output.append({"instr_id": k, "trajectory": v["path"], "a_t": v["a_t"]})
            if detailed_output:
                output[-1]["details"] = v["details"]
        return output

    def test(self, iters: int | None = None, args: Any = None, **kwargs: Any) -> None:
        self.env.reset_epoch(shuffle=(iters is not None))
        self.results = {}
        looped = False
        while True:
            for traj in self.rollout(**kwargs):
                if traj is None:
                    looped = True
                else:
                    self.results[traj["instr_id"]] = traj
            if looped:
                break
            preds = self.get_results(detailed_output=args.detailed_output)
            score_summary, current_metrics = self.env.eval_metrics([preds[-1]], args.dataset)
            print("Current case  -" + "".join("  %s: %.2f" % (m, v) for m, v in score_summary.items()))
            instr_id = preds[-1]["instr_id"]
            scan, gt_traj = self.env.gt_trajs[instr_id]
            preds[-1]["scan"] = scan
            preds[-1]["gt_traj"] = gt_traj
            preds[-1]["evaluation"] = current_metrics
            if args.save_pred:
                with open(os.path.join(args.pred_dir, "%s%s.json" % (CASE_PREFIX, instr_id)), "w") as out:
                    json.dump(preds[-1], out, sort_keys=True, indent=4, separators=(",", ": "))
        score_summary, _ = self.env.eval_metrics(preds, args.dataset)
        line = "All cases  -" + "".join("  %s: %.2f" % (m, v) for m, v in score_summary.items())
        write_to_record_file(line + "\n", os.path.join(args.log_dir, "valid.txt"))

    def rollout(self, **kwargs: Any) -> list:
        raise NotImplementedError


class ReplicaGPTAgent(ReplicaBaseAgent):
    """MapGPT's GPT agent with ``policy`` (a one-hop NavAgent) in place of the language model."""

    def __init__(self, args: Any, env: Any, rank: int = 0, policy: NavAgent | None = None) -> None:
        super().__init__(env)
        self.args = args
        self.policy = policy

    def _turn_and_step(self, i: int, ob: dict, option: int) -> None:
        sim = self.env.env.sims[i]
        cand = ob["candidate"][option]
        src_level, trg_level = ob["viewIndex"] // VIEWS_PER_ROW, cand["pointId"] // VIEWS_PER_ROW
        while src_level < trg_level:
            sim.makeAction([0], [0], [1])
            src_level += 1
        while src_level > trg_level:
            sim.makeAction([0], [0], [-1])
            src_level -= 1
        while sim.getState()[0].viewIndex != cand["pointId"]:
            sim.makeAction([0], [1], [0])
        assert cand["viewpointId"] == sim.getState()[0].navigableLocations[cand["idx"]].viewpointId
        sim.makeAction([cand["idx"]], [0], [0])

    def rollout(self, train_ml: Any = None, train_rl: bool = False, reset: bool = True) -> list:
        obs = self.env.reset() if reset else self.env._get_obs()
        traj = [{"instr_id": ob["instr_id"], "path": [[ob["viewpoint"]]], "details": {}, "a_t": {}} for ob in obs]
        if traj[0]["instr_id"] in self.results:
            return [None]
        self.policy.reset_batch([Episode(ob["instr_id"], ob["scan"], ob["viewpoint"], ob["heading"],
                                         ob["instruction"]) for ob in obs])
        for t in range(self.args.max_action_len):
            action = self.policy.act_batch([obs[0]], indices=[0])[0]
            ids = [c["viewpointId"] for c in obs[0]["candidate"]]
            a_t = 0 if action.stop else ids.index(action.path[0]) + 1
            traj[0]["a_t"][t] = a_t
            if a_t:
                self._turn_and_step(0, obs[0], a_t - 1)
                traj[0]["path"].append([self.env.env.sims[0].getState()[0].location.viewpointId])
            obs = self.env._get_obs()
            if a_t == 0:
                break
        return traj


def replica_main_gpt(args: Any, val_envs: dict[str, Any], agent_class: type, **agent_kwargs: Any) -> list[dict]:
    """MapGPT's ``main_gpt.valid``: the agent built once, ``test(args=args)`` per env; the last preds."""
    agent = agent_class(args, list(val_envs.values())[0], rank=0, **agent_kwargs)
    preds: list[dict] = []
    for env_name, env in val_envs.items():
        print(f"Start evaluating {env_name}")
        prefix = "submit" if args.detailed_output is False else "detail"
        if os.path.exists(os.path.join(args.pred_dir, "%s_%s.json" % (prefix, env_name))):
            print("Path already exists...")
            continue
        agent.logs = defaultdict(list)
        agent.env = env
        print("running...")
        agent.test(args=args)
        preds = agent.get_results(detailed_output=args.detailed_output)
    return preds
