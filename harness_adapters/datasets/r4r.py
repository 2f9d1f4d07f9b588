"""R4R ("Stay on the Path", Jain et al. 2019) built from R2R by the published procedure.

For every *ordered* pair ``(first, second)`` of R2R paths of one scan (a path paired with itself
included) whose end-to-start geodesic distance on the full navigation graph (3-D edge lengths, the
graph DUET evaluates on) is at most ``distance_threshold`` (3.0 m), R4R holds one path:

- ``path = first.path[:-1] + shortest(first.end, second.start) + second.path[1:]``
- ``instructions = [x + y for x in first.instructions for y in second.instructions]`` (joined with
  no separator, as published)
- ``distance = first.distance + d(first.end, second.start) + second.distance``
- ``heading`` of ``first``; ``path_id`` = the running index over the whole output; ``scan``
- ``shortest_path`` / ``shortest_path_distance``: from ``first``'s start to ``second``'s goal
- ``first_path_id`` / ``second_path_id``

Paths are taken scan by scan in order of the scan's first appearance in the R2R file, pairs in file
order. The file is written as the published generator writes it (``indent=2``, sorted keys), so an
R4R file made here reads like the released ones. Shortest paths are networkx Dijkstra on
:class:`~harness_adapters.builtin.connectivity.ScanGraph` (DUET's ``load_nav_graphs``), so the joins
are the ones DUET's ``shortest_paths`` would give.

On this project's R2R copy: val_seen 115 paths / 1,035 instructions (the published count);
val_unseen 5,026 / 45,234 (the published 45,162 came from another copy of R2R val_unseen).
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import networkx as nx

from tagavlm_plugin.config_utils import ConfigError

from ..builtin.connectivity import Connectivity
from ..builtin.episodes import (
    AnnotationError,
    annotation_splits,
    find_annotation_file,
    load_episodes_file,
    split_file,
)
from ..builtin.metrics import aggregate
from ..builtin.run_folder import write_bytes_atomic
from ..builtin.submission import validate_submission
from .base import Dataset, register_dataset
from .r2r import R2R_COLUMNS, duet_scores

JOIN_DISTANCE_M = 3.0
"""Largest end-to-start geodesic distance (metres) at which two R2R paths are joined."""
R4R_FILE = "R4R_{split}.json"
"""The released file names (DUET reads ``R4R_{split}_enc.json``, the same items plus encodings)."""


@dataclass(frozen=True)
class R4RSummary:
    """Counts printed by ``tagavlm make-r4r``."""

    paths: int
    instructions: int
    mean_distance: float
    mean_steps: float


def _r2r_items(episodes: list[dict], source: Path) -> list[dict]:
    """The validated per-instruction episodes folded back into R2R items, in file order."""
    items: dict[str, dict] = {}
    for episode in episodes:
        key = str(episode["path_id"])
        item = items.get(key)
        if item is None:
            if "distance" not in episode or len(episode["path"]) < 2:
                raise AnnotationError(source, [f"path_id {episode['path_id']}: R4R joins ground-truth paths, "
                                               "but this item has no 'distance' or no full 'path' (a test split?)"])
            item = items[key] = {key_: episode[key_] for key_ in ("scan", "path_id", "path", "heading", "distance")}
            item["instructions"] = []
        item["instructions"].append(episode["instruction"])
    return list(items.values())


class _ShortestPaths:
    """Single-source Dijkstra tables of one scan's graph, computed per source on first use.

    ``nx.single_source_dijkstra`` is what ``nx.all_pairs_dijkstra`` runs for each node, so paths and
    distances (tie-breaking included) equal DUET's all-pairs tables without computing all of them.
    """

    def __init__(self, graph: nx.Graph) -> None:
        self._graph = graph
        self._tables: dict[str, tuple[dict[str, float], dict[str, list[str]]]] = {}

    def _table(self, source: str) -> tuple[dict[str, float], dict[str, list[str]]]:
        table = self._tables.get(source)
        if table is None:
            table = self._tables[source] = nx.single_source_dijkstra(self._graph, source)
        return table

    def distance(self, a: str, b: str) -> float:
        return self._table(a)[0].get(b, math.inf)

    def path(self, a: str, b: str) -> list[str]:
        return list(self._table(a)[1][b])


def join_paths(items: list[dict], connectivity: Connectivity,
               distance_threshold: float = JOIN_DISTANCE_M) -> list[dict]:
    """R4R items from validated R2R items (dicts with scan, path_id, path, heading, distance, instructions)."""
    by_scan: dict[str, list[dict]] = {}
    for item in items:
        by_scan.setdefault(item["scan"], []).append(item)
    joined: list[dict] = []
    for scan, values in by_scan.items():
        shortest = _ShortestPaths(connectivity.graph(scan).graph)
        for first in values:
            end = first["path"][-1]
            for second in values:
                start = second["path"][0]
                gap = shortest.distance(end, start)
                if not gap <= distance_threshold:  # also refuses inf (another island of the graph)
                    continue
                source, target = first["path"][0], second["path"][-1]
                joined.append({
                    "path": first["path"][:-1] + shortest.path(end, start) + second["path"][1:],
                    "distance": first["distance"] + gap + second["distance"],
                    "instructions": [x + y for x in first["instructions"] for y in second["instructions"]],
                    "heading": first["heading"],
                    "path_id": len(joined),
                    "scan": scan,
                    "shortest_path_distance": shortest.distance(source, target),
                    "shortest_path": shortest.path(source, target),
                    "first_path_id": first["path_id"],
                    "second_path_id": second["path_id"],
                })
    return joined


def make_r4r(data_dir: str | Path, split: str, distance_threshold: float = JOIN_DISTANCE_M) -> list[dict]:
    """R4R items of R2R ``split`` under ``data_dir`` (the split validated whole first, as eval does)."""
    if not (isinstance(distance_threshold, (int, float)) and math.isfinite(distance_threshold)
            and distance_threshold >= 0):
        raise ConfigError(f"--distance-threshold: must be a finite number >= 0, got {distance_threshold!r}")
    source = split_file(data_dir, split)
    episodes = load_episodes_file(source)
    connectivity = Connectivity(data_dir, scans=sorted({episode["scan"] for episode in episodes}))
    episodes = load_episodes_file(source, connectivity)
    return join_paths(_r2r_items(episodes, source), connectivity, distance_threshold)


def summarize(items: list[dict]) -> R4RSummary:
    count = len(items)
    return R4RSummary(
        paths=count,
        instructions=sum(len(item["instructions"]) for item in items),
        mean_distance=sum(item["distance"] for item in items) / count if count else 0.0,
        mean_steps=sum(len(item["path"]) for item in items) / count if count else 0.0,
    )


def check_output_file(output: Path, overwrite: bool) -> None:
    """Refuse (before any work) a folder, an existing file without ``overwrite`` or an unwritable place."""
    if output.is_dir():
        raise ConfigError(f"--output: {output} is a folder; give the file to write (e.g. {output / R4R_FILE})")
    if output.exists() and not overwrite:
        raise ConfigError(f"--output: {output} exists; pass --overwrite to replace it")
    parent = output.parent
    ancestor = parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ConfigError(f"--output: {ancestor} is a file, so {output} cannot be created")
    if not os.access(ancestor, os.W_OK):
        raise ConfigError(f"--output: {ancestor} is not writable")


def write_r4r(items: list[dict], output: Path) -> None:
    """Write ``items`` as the published generator does, atomically (a temp file renamed into place).

    A failed write (a full disk) removes the temp file and raises ``errors.OutputWriteError`` naming
    ``output``: no torn file is ever left where an R4R file is expected.
    """
    output.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(output, json.dumps(items, indent=2, sort_keys=True, separators=(",", ": ")).encode("utf-8"))


R4R_DIRNAME = "r4r"


class R4R(Dataset):
    """R4R as DUET runs it (``main_nav.py --dataset r4r``): ``{data_dir}/r4r/R4R_{split}.json`` (or
    DUET's ``_enc`` variant; made by ``tagavlm make-r4r``), read as R2R-format items (``instr_id =
    "{path_id}_{k}"``), scored by DUET's ``_eval_item`` (SR, SPL, NE, OSR, TL, nDTW, SDTW, CLS at 3 m:
    the metrics R4R is read by); the submission has R2R's format."""

    name = "r4r"
    data_subdir = R4R_DIRNAME
    gt_record_keys = ("metrics",)
    summary_columns = R2R_COLUMNS

    def available_splits(self, data_dir: Path) -> list[str]:
        return annotation_splits(Path(data_dir) / R4R_DIRNAME, "R4R")

    def annotation_file(self, data_dir: Path, split: str) -> Path:
        folder = Path(data_dir) / R4R_DIRNAME
        path = find_annotation_file(folder, "R4R", split)
        if path is not None:
            return path
        known = self.available_splits(data_dir)
        raise ValueError(f"unknown R4R split {split!r}: no {folder / R4R_FILE.format(split=split)}"
                         + (f" (available: {', '.join(known)})" if known else
                            f"; make it with: tagavlm make-r4r --split {split} --output "
                            f"{folder / R4R_FILE.format(split=split)}"))

    def load(self, data_dir: Path, split: str, connectivity: Any, allow_non_walk_gt: bool = False) -> list[dict]:
        return load_episodes_file(self.annotation_file(data_dir, split), connectivity, allow_non_walk_gt)

    def score(self, env: Any, item: Mapping, record: Mapping) -> dict:
        return {"metrics": duet_scores(env, item, record)}

    def aggregate(self, records: Sequence[Mapping]) -> dict:
        return aggregate([r["metrics"] for r in records])

    def validate_submission(self, entries: object, items: Sequence[dict], connectivity: Any,
                            require_all: bool = True) -> None:
        validate_submission(entries, items, connectivity, require_all=require_all)


R4R_DATASET = register_dataset(R4R())
