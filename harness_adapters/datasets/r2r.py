"""R2R (Anderson et al. 2018), the default dataset: ``{data_dir}/r2r/R2R_{split}.json``.

Episodes as DUET's ``construct_instrs`` builds them (``instr_id = "{path_id}_{k}"``,
:mod:`harness_adapters.builtin.episodes`); per-episode scores are DUET's ``_eval_item`` (``metrics``)
and the official R2R evaluation's (``official``), :mod:`harness_adapters.builtin.metrics`; the
submission is the R2R leaderboard's (:mod:`harness_adapters.builtin.submission`).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..builtin import episodes as r2r_episodes
from ..builtin import metrics
from ..builtin.submission import validate_submission
from .base import Dataset, register_dataset

R2R_COLUMNS = (("TL", "lengths"), ("NE", "nav_error"), ("OSR", "oracle_sr"), ("SR", "sr"), ("SPL", "spl"),
               ("nDTW", "nDTW"), ("SDTW", "SDTW"), ("CLS", "CLS"), ("steps", "action_steps"))
"""The summary columns of the R2R-metric datasets (DUET's keys; rates x100)."""


def duet_scores(env: Any, item: Mapping, record: Mapping) -> dict:
    """DUET's ``_eval_item`` of one record on its episode (``env.shortest_distances[scan]``)."""
    return metrics.episode_metrics(env.shortest_distances[item["scan"]], record["trajectory"], item["path"])


class R2R(Dataset):
    name = "r2r"
    data_subdir = r2r_episodes.R2R_DIRNAME
    gt_record_keys = ("metrics", "official")
    summary_columns = R2R_COLUMNS

    def available_splits(self, data_dir: Path) -> list[str]:
        return r2r_episodes.available_splits(data_dir)

    def annotation_file(self, data_dir: Path, split: str) -> Path:
        return r2r_episodes.split_file(data_dir, split)

    def load(self, data_dir: Path, split: str, connectivity: Any, allow_non_walk_gt: bool = False) -> list[dict]:
        return r2r_episodes.load_episodes(data_dir, split, connectivity, allow_non_walk_gt)

    def score(self, env: Any, item: Mapping, record: Mapping) -> dict:
        graph = env.connectivity.graph(item["scan"])
        return {"metrics": duet_scores(env, item, record),
                "official": metrics.official_episode_metrics(graph.shortest_distances, graph.is_edge,
                                                             record["submission"], item["path"])}

    def aggregate(self, records: Sequence[Mapping]) -> dict:
        out = metrics.aggregate([r["metrics"] for r in records])
        out["official"] = metrics.aggregate_official([r["official"] for r in records])
        return out

    def summary_lines(self, averages: Mapping) -> list[str]:
        off = averages["official"]
        official = (f"official: SR {off['success_rate']:.4f}  OSR {off['oracle_rate']:.4f}  SPL {off['spl']:.4f}  "
                    f"NE {off['nav_error']:.3f}  TL {off['length']:.3f}")
        return super().summary_lines(averages) + [official]

    def validate_submission(self, entries: object, items: Sequence[dict], connectivity: Any,
                            require_all: bool = True) -> None:
        validate_submission(entries, items, connectivity, require_all=require_all)


R2R_DATASET = register_dataset(R2R())
