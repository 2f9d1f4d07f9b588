"""The ground truth the analysis commands score against, for any registered dataset.

``tagavlm compare``, ``plot`` and ``outcomes`` read results of R2R, R4R and REVERIE runs (and other
harnesses' predictions). This module gives them, per dataset:

- :func:`run_dataset`: which dataset a run folder holds (its ``run.json`` ``dataset`` field; absent:
  R2R), checked against an explicit ``--dataset``;
- :class:`GroundTruth`: a split's episodes loaded once with the dataset's own loader
  (``Dataset.load``: the whole file validated against connectivity), and :meth:`GroundTruth.score`,
  which checks a trajectory as the official evaluations do (:func:`builtin.submission.check_walk`:
  from the start, every hop an edge) and scores it with ``Dataset.score`` — the code ``tagavlm eval``
  scores its own records with.

Every problem is a one-line ``ConfigError`` naming the file and the episode.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.errors import read_json_file

from ..builtin.submission import SubmissionError, check_walk
from ..datasets import DEFAULT_DATASET, Dataset, get_dataset

RUN_FILE = "run.json"
"""``tagavlm eval``'s run record beside ``results.jsonl`` (``builtin.evaluate.RUN_FILE``)."""


def read_run_record(results: Path) -> dict[str, Any]:
    """The ``run.json`` beside ``results`` (a ``results.jsonl``) as a dict; ``{}`` when there is none."""
    run_file = results.parent / RUN_FILE
    if not run_file.is_file():
        return {}
    run = read_json_file(run_file, "run record", ConfigError)
    if not isinstance(run, dict):
        raise ConfigError(f"{run_file}: expected a JSON object (a tagavlm eval run record), got {type(run).__name__}")
    for key in ("agent", "split", "data_dir", "dataset"):
        value = run.get(key)
        if value is not None and not isinstance(value, str):
            raise ConfigError(f"{run_file}: {key!r} must be a string, got {value!r:.60}")
    return run


def run_dataset(run: Mapping[str, Any], explicit: str | None, where: Path) -> Dataset:
    """The dataset of a run (``run["dataset"]``; absent: R2R). An explicit ``--dataset`` that names
    another one is refused: the run's episodes would be scored by the wrong rules."""
    recorded = run.get("dataset")
    dataset = get_dataset(recorded, f"{where.parent / RUN_FILE}: dataset") if recorded is not None else None
    if explicit is not None:
        wanted = get_dataset(explicit, "--dataset")
        ran = dataset.name if dataset is not None else DEFAULT_DATASET
        if wanted.name != ran:
            said = "its run.json says so" if dataset is not None else "its run.json names no dataset"
            raise ConfigError(f"{where}: a run on {ran} ({said}), not on --dataset {wanted.name}")
        return wanted
    return dataset or get_dataset(None)


def resolve_dataset(dataset: str | Dataset | None) -> Dataset:
    """``dataset`` as a registered :class:`Dataset` (``None``: R2R); an unknown name names the flag."""
    return dataset if isinstance(dataset, Dataset) else get_dataset(dataset, "--dataset")


class GroundTruth:
    """Episodes and scoring of one dataset under ``data_dir`` (splits loaded on first use)."""

    def __init__(self, data_dir: str | Path, dataset: str | Dataset | None = None) -> None:
        from ..builtin.connectivity import Connectivity

        self.data_dir = Path(data_dir)
        self.dataset = resolve_dataset(dataset)
        self.connectivity = Connectivity(self.data_dir)
        self.env = SimpleNamespace(shortest_distances=self.connectivity.shortest_distances,
                                   connectivity=self.connectivity)
        """What ``Dataset.score`` reads (the built-in env's ``shortest_distances`` and ``connectivity``)."""
        self._splits: dict[str, tuple[list[dict], dict[str, dict]]] = {}

    def splits(self) -> list[str]:
        return self.dataset.available_splits(self.data_dir)

    def _load(self, split: str) -> tuple[list[dict], dict[str, dict]]:
        if split not in self._splits:
            episodes = self.dataset.load(self.data_dir, split, self.connectivity)
            self._splits[split] = (episodes, {e["instr_id"]: e for e in episodes})
        return self._splits[split]

    def episodes(self, split: str) -> list[dict]:
        """The split's episode dicts in file order (validated whole by the dataset's loader)."""
        return self._load(split)[0]

    def by_id(self, split: str) -> dict[str, dict]:
        return self._load(split)[1]

    def item(self, split: str, instr_id: str, source: Path) -> dict:
        """The episode ``instr_id`` of ``split``; refused when it is not one or has no ground truth."""
        item = self.by_id(split).get(instr_id)
        if item is None:
            raise ConfigError(f"{source}: instr_id {instr_id!r} is not an episode of {self.dataset.name} {split}")
        if not self.dataset.has_gt(item):
            raise ConfigError(f"{source}: {self.dataset.name} {split} has no ground truth (instr_id {instr_id})")
        return item

    def score(self, item: Mapping, record: Mapping, source: Path) -> dict:
        """``Dataset.score`` of ``record`` (``trajectory``, plus ``submission`` / ``pred_obj_id`` where the
        dataset reads them) on its episode, after :func:`check_walk`; problems name ``source``."""
        instr_id = item["instr_id"]
        graph = self.connectivity.graph(item["scan"])
        try:
            check_walk([vp for step in record["trajectory"] for vp in step], item["path"][0], graph,
                       f"instr_id {instr_id}", label="path")
            return self.dataset.score(self.env, item, record)
        except (KeyError, ValueError) as exc:
            raise ConfigError(f"{source}: {exc}" if isinstance(exc, SubmissionError)
                              else f"{source}: instr_id {instr_id}: {exc}") from None


def submission_triples(trajectory: list[list[str]]) -> list[list]:
    """A nested trajectory as leaderboard triples ``[vp, 0, 0]`` (what R2R's official scorer reads:
    only the viewpoints count)."""
    return [[vp, 0.0, 0.0] for step in trajectory for vp in step]


__all__ = ["GroundTruth", "RUN_FILE", "read_run_record", "resolve_dataset", "run_dataset", "submission_triples"]
