"""The on-disk format of SAP (single-step action prediction) samples.

``tagavlm build-sap`` replays every ground-truth path through :class:`~tagavlm_plugin.topo_map.TopoMap`
and writes one :class:`SapSample` per step into a folder::

    OUT/manifest.json     counts, sources (with SHA-256), the builder config and its hash
    OUT/samples.jsonl     one JSON object per line, instructions in source order, steps in order

A sample is the agent's state when it stands at ground-truth step ``step`` (teacher forcing):
the map after ``step + 1`` updates, the prompt node order it implies, the image of each node, the
node-to-node distances, and the label (the next ground-truth viewpoint, or stop at the goal). The
graph is stored in full (``TopoMap.to_dict``) so the training side rebuilds the *same* map object
the agent has and renders its prompt through the shared prompt builder, whatever prompt variant
training uses; ``node_order``, ``node_images`` and ``node_distances`` are the derived views, kept for
readers that do not want to rebuild maps (and checked against the rebuilt map by the dataset).

This module is plain Python (no torch), so the builder in ``harness_adapters`` can use it cheaply.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

from ..errors import read_json_file

if TYPE_CHECKING:  # numpy is imported where it is used, so importing this module stays cheap
    import numpy as np

SAP_FORMAT = "tagavlm-sap"
"""``manifest.json["format"]`` of a sample folder."""
SAP_FORMAT_VERSION = 1
"""Bumped when a sample's keys or meaning change."""
SAMPLES_FILENAME = "samples.jsonl"
MANIFEST_FILENAME = "manifest.json"

DISTANCE_DECIMALS = 4
"""Stored node distances are rounded to 0.1 mm: far below the position noise of Matterport3D and
small enough to keep a full R2R build to a few hundred MB. Training recomputes exact values."""

SAMPLE_KEYS = (
    "instr_id", "source", "scan", "step", "instruction", "viewpoint", "graph",
    "node_order", "node_images", "node_distances", "label_viewpoint", "label_node_id",
)
"""Keys of every sample line, in the order they are written."""


@dataclass(frozen=True)
class SapSample:
    """One training step: the agent at ground-truth step ``step`` of instruction ``instr_id``."""

    instr_id: str
    """``"{path_id}_{k}"`` as in the annotation file (unique within its source)."""
    source: str
    """Name of the annotation source (``r2r_train``, or an augmentation file's stem)."""
    scan: str
    step: int
    """0-based index of ``viewpoint`` in the ground-truth path."""
    instruction: str
    viewpoint: str
    """Where the agent stands: ``gt_path[step]``."""
    graph: dict[str, Any]
    """``TopoMap.to_dict()`` after the update at ``viewpoint``."""
    node_order: list[str]
    """``TopoMap.node_order()``: prompt id ``i + 1`` is ``node_order[i]`` (0 is stop)."""
    node_images: list[dict[str, Any]]
    """Per node in ``node_order``: ``{"kind": "panorama", "viewpoint"}`` for visited/current nodes,
    ``{"kind": "views", "viewpoint", "views": [[from_vp, view_index], ...]}`` for candidates."""
    node_distances: list[list[float]]
    """(N, N) metres between ``node_order`` nodes (unreachable: ``topo_map.UNREACHABLE_DISTANCE_M``)."""
    label_viewpoint: str | None
    """The next ground-truth viewpoint, or ``None`` for stop (only at the last step)."""
    label_node_id: int
    """Prompt id of the label in the global action space (0 = stop)."""

    @property
    def is_stop(self) -> bool:
        return self.label_viewpoint is None

    def to_json(self) -> str:
        """One line of ``samples.jsonl`` (fixed key order, so reruns are byte-identical)."""
        return json.dumps({k: getattr(self, k) for k in SAMPLE_KEYS}, ensure_ascii=False, separators=(",", ":"))

    @classmethod
    def from_json(cls, line: str, where: str = "sample") -> "SapSample":
        """Parse one line; ValueError names ``where`` (file:line) and the missing/bad key."""
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{where}: not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(data).__name__}")
        missing = [k for k in SAMPLE_KEYS if k not in data]
        if missing:
            raise ValueError(f"{where}: missing key {missing[0]!r}")
        sample = cls(**{k: data[k] for k in SAMPLE_KEYS})
        n = len(sample.node_order)
        if len(sample.node_images) != n or len(sample.node_distances) != n:
            raise ValueError(f"{where}: node_images / node_distances must have one entry per node_order entry ({n})")
        if not 0 <= sample.label_node_id <= n:
            raise ValueError(f"{where}: label_node_id {sample.label_node_id} outside 0..{n}")
        if (sample.label_node_id == 0) != (sample.label_viewpoint is None):
            raise ValueError(f"{where}: label_node_id 0 (stop) must go with label_viewpoint null")
        if sample.label_viewpoint is not None and sample.node_order[sample.label_node_id - 1] != sample.label_viewpoint:
            raise ValueError(
                f"{where}: label_node_id {sample.label_node_id} is not label_viewpoint {sample.label_viewpoint!r}"
            )
        return sample


def sample_files(path: str | os.PathLike) -> Path:
    """The ``samples.jsonl`` of a sample folder, or ``path`` itself when it is a ``.jsonl`` file."""
    p = Path(path)
    if p.is_dir():
        p = p / SAMPLES_FILENAME
    if not p.is_file():
        raise FileNotFoundError(f"SAP samples not found: {p} (build them with `tagavlm build-sap`)")
    return p


def read_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    """``manifest.json`` of a sample folder; ValueError when it is not a finished SAP build."""
    path = Path(folder) / MANIFEST_FILENAME
    if not path.is_file():
        raise FileNotFoundError(f"SAP manifest not found: {path}")
    manifest = read_json_file(path, "SAP manifest")
    if not isinstance(manifest, dict):
        raise ValueError(f"{path}: a SAP manifest must be a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != SAP_FORMAT:
        raise ValueError(f"{path}: format is {manifest.get('format')!r}, expected {SAP_FORMAT!r}")
    if manifest.get("version") != SAP_FORMAT_VERSION:
        raise ValueError(f"{path}: version {manifest.get('version')!r}, this code reads {SAP_FORMAT_VERSION}")
    return manifest


def line_spans(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(offsets, lengths)`` int64 arrays of every complete line, for random access by
    ``os.pread`` (thread-safe, nothing held in memory but two integers per sample)."""
    import numpy as np

    offsets: list[int] = []
    lengths: list[int] = []
    pos = 0
    with open(path, "rb") as fh:
        for line in fh:
            if not line.endswith(b"\n"):
                break  # a partial last line (interrupted build) is not a sample
            if line.strip():
                offsets.append(pos)
                lengths.append(len(line))
            pos += len(line)
    return np.asarray(offsets, dtype=np.int64), np.asarray(lengths, dtype=np.int64)


def iter_samples(path: str | os.PathLike) -> Iterator[SapSample]:
    """Stream the samples of a folder or ``.jsonl`` file in file order."""
    file = sample_files(path)
    with open(file, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if line.strip():
                yield SapSample.from_json(line, f"{file}:{lineno}")
