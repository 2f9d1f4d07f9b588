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

On a grounding task (REVERIE) an instruction's navigation samples are followed by one
:class:`GroundingSample` when its target is among the objects visible from the last ground-truth
viewpoint: the instruction, those objects (each shown by its largest box, in the boxes file's order)
and the target. Its line carries ``"kind": "grounding"``; navigation lines have no ``kind`` key, so
their bytes are those of version 1 builds. :func:`parse_sample` reads either.

This module is plain Python (no torch), so the builder in ``harness_adapters`` can use it cheaply.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

from ..constants import NUM_VIEWS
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
"""Keys of every navigation sample line, in the order they are written."""
KIND_KEY = "kind"
GROUNDING_KIND = "grounding"
"""``line["kind"]`` of a grounding sample (navigation lines have no ``kind``)."""
GROUNDING_KEYS = (KIND_KEY, "instr_id", "source", "scan", "step", "instruction", "viewpoint", "objects",
                  "target_obj_id")
"""Keys of every grounding sample line, in the order they are written."""
OBJECT_KEYS = ("obj_id", "view_index", "box")
"""Keys of each entry of a grounding sample's ``objects``."""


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
        return cls.from_dict(_json_object(line, where), where)

    @classmethod
    def from_dict(cls, data: dict, where: str = "sample") -> "SapSample":
        """A parsed navigation line; ValueError names ``where`` and the missing/bad key."""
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


@dataclass(frozen=True)
class GroundingSample:
    """The grounding step of one instruction: at its last ground-truth viewpoint, which visible object
    is the target. The prompt is :func:`tagavlm_plugin.grounding.build_grounding_prompt` of
    ``instruction`` and :meth:`crops`; the answer names ``target_obj_id``."""

    instr_id: str
    source: str
    scan: str
    step: int
    """Index of ``viewpoint`` in the ground-truth path (its last step, where the stop sample is)."""
    instruction: str
    viewpoint: str
    """Where the agent stopped: the last ground-truth viewpoint; every crop is one of its views."""
    objects: list[dict[str, Any]]
    """The objects visible from ``viewpoint``, in prompt order: ``{"obj_id", "view_index", "box": [x,
    y, w, h]}`` with the view where the object's box is largest (640 x 480 view pixels)."""
    target_obj_id: str
    """The instruction's target (one of ``objects``)."""
    kind: str = GROUNDING_KIND

    @property
    def is_stop(self) -> bool:
        return False

    def crops(self) -> list:
        """``objects`` as :class:`tagavlm_plugin.grounding.ObjectCrop` (prompt order)."""
        from ..grounding import ObjectCrop

        return [ObjectCrop(o["obj_id"], self.viewpoint, int(o["view_index"]), tuple(float(v) for v in o["box"]))
                for o in self.objects]

    def to_json(self) -> str:
        """One line of ``samples.jsonl`` (fixed key order)."""
        return json.dumps({k: getattr(self, k) for k in GROUNDING_KEYS}, ensure_ascii=False, separators=(",", ":"))

    @classmethod
    def from_dict(cls, data: dict, where: str = "sample") -> "GroundingSample":
        """A parsed grounding line; ValueError names ``where`` and the missing/bad key or object."""
        missing = [k for k in GROUNDING_KEYS if k not in data]
        if missing:
            raise ValueError(f"{where}: missing key {missing[0]!r}")
        sample = cls(**{k: data[k] for k in GROUNDING_KEYS})
        if not isinstance(sample.objects, list) or not sample.objects:
            raise ValueError(f"{where}: 'objects' must be a non-empty list of visible objects")
        ids = []
        for n, obj in enumerate(sample.objects):
            if not isinstance(obj, dict) or any(k not in obj for k in OBJECT_KEYS):
                raise ValueError(f"{where}: objects[{n}] must be an object with keys {', '.join(OBJECT_KEYS)}")
            view, box = obj["view_index"], obj["box"]
            if isinstance(view, bool) or not isinstance(view, int) or not 0 <= view < NUM_VIEWS:
                raise ValueError(f"{where}: objects[{n}].view_index must be a view index 0-{NUM_VIEWS - 1}, "
                                 f"got {view!r:.40}")
            if (not isinstance(box, list) or len(box) != 4
                    or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in box)
                    or not (box[2] > 0 and box[3] > 0)):
                raise ValueError(f"{where}: objects[{n}].box must be [x, y, w, h] with w, h > 0, got {box!r:.60}")
            ids.append(str(obj["obj_id"]))
        if len(set(ids)) != len(ids):
            raise ValueError(f"{where}: object ids repeat in 'objects': {ids}")
        if str(sample.target_obj_id) not in ids:
            raise ValueError(f"{where}: target_obj_id {sample.target_obj_id!r} is not one of the objects {ids}")
        return sample


Sample = SapSample | GroundingSample
"""What one line of ``samples.jsonl`` holds."""


def _json_object(line: str, where: str) -> dict:
    try:
        data = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(data).__name__}")
    return data


def parse_sample(line: str, where: str = "sample") -> Sample:
    """One line of ``samples.jsonl``: a :class:`GroundingSample` when its ``kind`` says so, else a
    navigation :class:`SapSample`; ValueError names ``where`` and the bad key."""
    data = _json_object(line, where)
    kind = data.get(KIND_KEY)
    if kind is None:
        return SapSample.from_dict(data, where)
    if kind == GROUNDING_KIND:
        return GroundingSample.from_dict(data, where)
    raise ValueError(f"{where}: unknown sample kind {kind!r} (this code reads navigation and {GROUNDING_KIND!r})")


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


def iter_samples(path: str | os.PathLike) -> Iterator[Sample]:
    """Stream the samples (navigation and grounding) of a folder or ``.jsonl`` file in file order."""
    file = sample_files(path)
    with open(file, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if line.strip():
                yield parse_sample(line, f"{file}:{lineno}")
