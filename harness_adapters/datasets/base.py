"""What a benchmark is to the built-in harness: a :class:`Dataset` module, registered by name.

A dataset owns everything that differs between R2R, R4R and REVERIE on the same Matterport3D graphs:
where its annotation files live and how they are read (instruction ids, splits, validation), which
episodes have ground truth, the success rule and metrics of one episode and their averages, the
summary lines ``tagavlm eval`` prints, and the leaderboard submission (its entries and validator).
The episode loop, the env, the run folder (lock, resume, shards) and the agents are shared.

Adding a benchmark (RxR-en, SOON, ...) is one module that subclasses :class:`Dataset` and calls
:func:`register_dataset`, plus its tests; ``--dataset NAME`` then works on every command that takes
it. ``docs/ARCHITECTURE.md`` ("How to add a dataset") lists what a module provides.

Episode dicts are DUET's (``instr_id``, ``scan``, ``path_id``, ``path``, ``heading``,
``instruction``, and ``distance`` where the split has ground truth); a dataset may add keys (REVERIE:
``obj_id``, ``goal_viewpoints``). A *record* is one line of ``results.jsonl``: the episode's
``instr_id``, ``scan``, ``trajectory`` (DUET's nested form), ``submission`` (flattened ``[viewpoint,
heading, elevation]`` triples), ``decisions``, ``forced_stop`` (and ``pred_obj_id`` on a grounding
task), plus what :meth:`Dataset.score` adds.
"""
from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

DEFAULT_DATASET = "r2r"


class Dataset(abc.ABC):
    """One benchmark on the Matterport3D navigation graphs (see the module docstring)."""

    name: ClassVar[str]
    """Registry name (``--dataset NAME``)."""
    data_subdir: ClassVar[str]
    """Folder of ``data_dir`` that holds the annotation files (beside ``connectivity/``)."""
    gt_record_keys: ClassVar[tuple[str, ...]] = ("metrics",)
    """Keys :meth:`score` adds to a record (checked on resume for splits with ground truth)."""
    grounding: ClassVar[bool] = False
    """True when an episode also predicts an object (REVERIE): records carry ``pred_obj_id``."""
    summary_columns: ClassVar[tuple[tuple[str, str], ...]] = ()
    """``(label, metrics key)`` columns of the summary table :meth:`summary_lines` prints."""

    # -- data ---------------------------------------------------------------------------------
    @abc.abstractmethod
    def available_splits(self, data_dir: Path) -> list[str]:
        """Splits with an annotation file under ``data_dir``."""

    @abc.abstractmethod
    def annotation_file(self, data_dir: Path, split: str) -> Path:
        """The annotation file of ``split``; ValueError naming the available splits when there is none."""

    def data_files(self, data_dir: Path, split: str) -> list[Path]:
        """Every file besides connectivity that the split's results depend on (fingerprinted)."""
        return [self.annotation_file(data_dir, split)]

    @abc.abstractmethod
    def load(self, data_dir: Path, split: str, connectivity: Any, allow_non_walk_gt: bool = False) -> list[dict]:
        """The split's episode dicts in file order, validated whole against ``connectivity``
        (an ``AnnotationError`` naming the file and every bad item)."""

    def has_gt(self, item: Mapping) -> bool:
        """Whether ``item`` can be scored (test splits have no ground truth)."""
        return "distance" in item or len(item["path"]) > 1

    def object_boxes(self, data_dir: Path) -> Any:
        """The objects visible from each viewpoint (``datasets.reverie.ObjectBoxes``) for a grounding task."""
        return None

    # -- scoring ------------------------------------------------------------------------------
    @abc.abstractmethod
    def score(self, env: Any, item: Mapping, record: Mapping) -> dict:
        """What one finished episode adds to its record (``{"metrics": {...}, ...}``); ``env`` gives
        ``shortest_distances[scan]`` and ``connectivity``. ValueError when it cannot be scored."""

    @abc.abstractmethod
    def aggregate(self, records: Sequence[Mapping]) -> dict:
        """The averages over scored records that ``metrics.json`` holds (besides agent/split/episodes)."""

    def summary_lines(self, metrics: Mapping) -> list[str]:
        """The table ``tagavlm eval`` prints under its header line."""
        names = " ".join(f"{name:>7}" for name, _ in self.summary_columns)
        values = " ".join(f"{metrics[key]:7.2f}" for _, key in self.summary_columns)
        return [names, values]

    # -- submission ---------------------------------------------------------------------------
    def submission_entry(self, record: Mapping) -> dict:
        """The leaderboard entry of one record (R2R: ``instr_id`` and the flattened trajectory)."""
        return {"instr_id": record["instr_id"], "trajectory": [list(t) for t in record["submission"]]}

    @abc.abstractmethod
    def validate_submission(self, entries: object, items: Sequence[dict], connectivity: Any,
                            require_all: bool = True) -> None:
        """Raise ``SubmissionError`` naming the first bad entry of a parsed submission."""


_REGISTRY: dict[str, Dataset] = {}


def register_dataset(dataset: Dataset, overwrite: bool = False) -> Dataset:
    """Make ``dataset`` available as ``--dataset {dataset.name}``."""
    if dataset.name in _REGISTRY and not overwrite:
        raise ValueError(f"dataset {dataset.name!r} is already registered (pass overwrite=True to replace it)")
    _REGISTRY[dataset.name] = dataset
    return dataset


def registered() -> dict[str, Dataset]:
    """The registry (``harness_adapters.datasets`` imports the built-in modules, which register themselves)."""
    return dict(_REGISTRY)
