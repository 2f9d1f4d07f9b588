"""SAP sample builder: replay ground-truth paths through the agent's topological map.

Single-step action prediction (DESIGN.md §1.5) trains on the states the agent would be in if it
followed the ground truth (teacher forcing). For every instruction and every step ``t`` of its
ground-truth path the builder does exactly what the agent does at inference — it calls
``TopoMap.update`` at ``path[t]`` with the harness's candidate list there (seen while facing the
direction of arrival) — and writes one :class:`~tagavlm_plugin.training.samples.SapSample`: the map,
its node order, the node images, the distances, and the label (``path[t + 1]``, or stop at the
goal). The sample count is therefore ``Σ len(path)`` over instructions, with exactly one stop per
instruction, at its goal.

The builder lives in ``harness_adapters`` because the candidate list is harness knowledge
(``candidates.make_candidates``, DUET's closed form); it hands the map the typed candidates
(``agent_api.CandidateView``, through ``observations.from_duet``) that the agent reads at inference.
The sample format and everything downstream are harness-independent (``tagavlm_plugin.training``).

Sources are splits of a registered dataset (``--dataset r2r|r4r|reverie``, read by the dataset
module's own loader) or augmentation files in R2R format. On a grounding dataset (REVERIE) each
instruction's navigation samples along its annotated path are followed by one grounding sample
(:class:`~tagavlm_plugin.training.samples.GroundingSample`) when its target object is among the
objects visible from the path's last viewpoint; the others are counted (``grounding_skipped``).
R4R gives navigation samples along its long reference paths, nothing else.

Streaming and resumable: instructions are processed in source order and each one's samples are
appended in one write and flushed. A rerun into the same folder checks the config and source
hashes, drops a partially written instruction, and continues; the finished folder is
byte-identical to an uninterrupted build (no timestamps in the manifest).

    tagavlm build-sap --data-dir $DATA --split train --output data/sap/r2r_train
    tagavlm build-sap --data-dir $DATA --dataset reverie --split train --output data/sap/reverie_train
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

from tagavlm_plugin.constants import HORIZON_ROW, STOP_NODE_ID, VIEWS_PER_ROW
from tagavlm_plugin.topo_map import CandidateObs, TopoMap
from tagavlm_plugin.training.samples import (
    DISTANCE_DECIMALS,
    MANIFEST_FILENAME,
    SAMPLES_FILENAME,
    SAP_FORMAT,
    SAP_FORMAT_VERSION,
    GroundingSample,
    SapSample,
)

from ..datasets import DEFAULT_DATASET, get_dataset
from ..observations import from_duet
from .candidates import make_candidates, view_toward
from .connectivity import CONNECTIVITY_DIRNAME, CONNECTIVITY_SUFFIX, Connectivity
from .episodes import check_episodes, load_episodes_file, snap_heading
from .run_folder import open_run_folder, write_json_atomic

STATUS_IN_PROGRESS = "in_progress"
STATUS_COMPLETE = "complete"
HASH_CHUNK_BYTES = 1 << 20
RUN_KIND = "build-sap"


@dataclass(frozen=True)
class SapSource:
    """One annotation file and the connectivity its scans live in."""

    name: str
    """Short name stored in every sample's ``source`` (``r2r_train``, ``reverie_train``, ``aug0``...)."""
    annotations: Path
    """The annotation file: a dataset split's (``split`` set), or an ``R2R_*.json``-format file
    ``[{scan, path_id, path, heading, instructions}, ...]`` (an augmentation, ``split`` None)."""
    data_dir: Path
    """Folder holding ``connectivity/`` with ``{scan}_connectivity.json`` for the file's scans (and,
    for a dataset split, the dataset's folder)."""
    dataset: str = DEFAULT_DATASET
    """Registered dataset (``harness_adapters.datasets``) whose loader reads ``split``."""
    split: str | None = None
    """The dataset split ``annotations`` is; None: an R2R-format file read by the R2R reader."""

    def to_json_dict(self) -> dict:
        """The manifest's record of the source. An R2R source is recorded as it was before sources
        named their dataset, so R2R builds (manifest, config hash) stay byte-identical."""
        out = {"name": self.name, "annotations": str(self.annotations), "data_dir": str(self.data_dir)}
        if self.dataset != DEFAULT_DATASET:
            out.update(dataset=self.dataset, split=self.split)
        return out


@dataclass(frozen=True)
class SapBuildConfig:
    """Everything that determines the output bytes (its hash goes into the manifest)."""

    sources: tuple[SapSource, ...]
    distance_decimals: int = DISTANCE_DECIMALS
    max_instructions: int | None = None
    """Build only the first N instructions over all sources (quick looks, tests)."""
    format_version: int = field(default=SAP_FORMAT_VERSION)

    def __post_init__(self) -> None:
        if not self.sources:
            raise ValueError("SapBuildConfig.sources: at least one annotation source is needed")
        names = [s.name for s in self.sources]
        if len(set(names)) != len(names):
            raise ValueError(f"SapBuildConfig.sources: duplicate source names {names}")
        if self.max_instructions is not None and self.max_instructions < 1:
            raise ValueError(f"SapBuildConfig.max_instructions: must be >= 1, got {self.max_instructions}")

    def to_json_dict(self) -> dict:
        out = json.loads(json.dumps(asdict(self), default=str))
        out["sources"] = [source.to_json_dict() for source in self.sources]
        return out

    @property
    def grounding(self) -> bool:
        """Whether a source is a grounding dataset's (then the manifest counts grounding samples)."""
        return any(get_dataset(source.dataset).grounding for source in self.sources)

    def config_hash(self) -> str:
        return _sha256_bytes(json.dumps(self.to_json_dict(), sort_keys=True).encode("utf-8"))


@dataclass
class SapBuildReport:
    """What a build did (also the ``counts`` of the manifest)."""

    instructions: int = 0
    samples: int = 0
    stop_samples: int = 0
    resumed_instructions: int = 0
    """Instructions found complete in the output folder and skipped."""
    seconds: float = 0.0
    max_nodes: int = 0
    per_source: dict[str, int] = field(default_factory=dict)
    """All samples (navigation and grounding) per source name."""
    grounding_samples: int = 0
    """Grounding samples (one per instruction whose target is visible from its last viewpoint)."""
    grounding_skipped: int = 0
    """Instructions with a target that is not among the objects visible from their last viewpoint."""
    max_objects: int = 0
    """Most candidate objects in one grounding sample (images of its prompt)."""

    @property
    def navigation_samples(self) -> int:
        return self.samples - self.grounding_samples


# --------------------------------------------------------------------------- hashing helpers
def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(HASH_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _connectivity_hash(data_dir: Path, scans: Sequence[str]) -> str:
    """One hash over the connectivity files of ``scans`` (sorted by name)."""
    digest = hashlib.sha256()
    for scan in sorted(set(scans)):
        path = data_dir / CONNECTIVITY_DIRNAME / f"{scan}{CONNECTIVITY_SUFFIX}"
        if not path.is_file():
            raise FileNotFoundError(f"connectivity file for scan {scan!r} not found: {path}")
        digest.update(f"{path.name}:{_sha256_file(path)}\n".encode("utf-8"))
    return digest.hexdigest()


# --------------------------------------------------------------------------- sources
def dataset_split_source(data_dir: str | os.PathLike, split: str, dataset: str | None = DEFAULT_DATASET) -> SapSource:
    """The split ``split`` of the registered ``dataset`` in a data dir (a folder with the dataset's
    folder, e.g. ``r2r/`` or ``reverie/``, and ``connectivity/``), named ``{dataset}_{split}``.

    An unknown dataset is a ``ConfigError`` naming ``dataset`` and the registered ones; an unknown
    split a ValueError naming the available ones.
    """
    module = get_dataset(dataset)
    return SapSource(name=f"{module.name}_{split}", annotations=module.annotation_file(Path(data_dir), split),
                     data_dir=Path(data_dir), dataset=module.name, split=split)


def r2r_split_source(data_dir: str | os.PathLike, split: str) -> SapSource:
    """The R2R split ``split`` of a data dir (a folder with ``r2r/`` and ``connectivity/``)."""
    return dataset_split_source(data_dir, split, DEFAULT_DATASET)


def augmentation_source(annotations: str | os.PathLike, connectivity: str | os.PathLike, name: str) -> SapSource:
    """An augmentation file (R2R format, e.g. ScaleVLN/HM3D) with its own connectivity.

    ``connectivity`` is either a data dir holding ``connectivity/`` or that folder itself.
    """
    ann = Path(annotations)
    if not ann.is_file():
        raise FileNotFoundError(f"augmentation annotations not found: {ann}")
    conn = Path(connectivity)
    if (conn / CONNECTIVITY_DIRNAME).is_dir():
        data_dir = conn
    elif conn.is_dir() and conn.name == CONNECTIVITY_DIRNAME:
        data_dir = conn.parent
    else:
        raise FileNotFoundError(
            f"augmentation connectivity not found: {conn} (give a folder named {CONNECTIVITY_DIRNAME}/ "
            f"or one that contains it)"
        )
    return SapSource(name=name, annotations=ann, data_dir=data_dir)


def _source_episodes(source: SapSource) -> tuple[list[dict], Connectivity]:
    """Episodes (one per instruction, file order) of ``source``, validated against its graphs.

    A dataset split is read by its dataset module (``Dataset.load``: REVERIE's episodes carry
    ``obj_id`` and ``goal_viewpoints``); an augmentation file by the harness's one R2R reader
    (``episodes.load_episodes_file``). Either way the connectivity is restricted to the scans the
    file names, because an augmentation folder need not have a ``scans.txt``; so the file is read
    first and checked against it afterwards (a dataset's loader checks it itself).
    """
    if source.split is None:
        episodes = load_episodes_file(source.annotations)
        connectivity = Connectivity(source.data_dir, scans=sorted({ep["scan"] for ep in episodes}))
        check_episodes(episodes, connectivity, source.annotations)
        return episodes, connectivity
    connectivity = Connectivity(source.data_dir)
    episodes = get_dataset(source.dataset).load(source.data_dir, source.split, connectivity)
    return episodes, connectivity


def _source_boxes(source: SapSource):
    """The object boxes of a grounding dataset's source (``datasets.reverie.ObjectBoxes``), else None."""
    if source.split is None:
        return None
    dataset = get_dataset(source.dataset)
    return dataset.object_boxes(source.data_dir) if dataset.grounding else None


# --------------------------------------------------------------------------- replay
def _arrival_view(graph, previous: str | None, viewpoint: str, start_heading: float) -> int:
    """The view the agent faces on arrival: the start heading at step 0 (horizon row), else the
    view (``pointId``) in which ``viewpoint`` was seen from ``previous`` (DUET's teleport rule)."""
    if previous is None:
        _, col = snap_heading(start_heading)
        return HORIZON_ROW * VIEWS_PER_ROW + col
    try:
        return view_toward(graph, previous, viewpoint)
    except ValueError:
        raise ValueError(f"scan {graph.scan}: ground-truth hop {previous} -> {viewpoint} is not a "
                         "navigation-graph edge") from None


def _observed_candidates(graph, viewpoint: str, view_index: int) -> list[CandidateObs]:
    """What the agent adds to its map at ``viewpoint``: the harness's candidates as the typed
    observation gives them (``Observation.candidates``), each a viewpoint, position and view."""
    native = {"viewpoint": viewpoint, "candidate": make_candidates(graph, viewpoint, view_index)}
    return [CandidateObs(c.viewpoint, c.position, c.view_index) for c in from_duet(native).candidates]


def _round(value: float, decimals: int) -> float:
    out = round(float(value), decimals)
    return 0.0 if out == 0 else out  # no "-0.0" in the output


def replay_episode(episode: dict, graph, source_name: str, decimals: int = DISTANCE_DECIMALS) -> list[SapSample]:
    """All SAP samples of one instruction: one per ground-truth step, stop at the last."""
    path: list[str] = episode["path"]
    if len(path) < 2:
        raise ValueError(
            f"instruction {episode['instr_id']}: ground-truth path has {len(path)} viewpoint(s); "
            "SAP needs a full path (the test split has none)"
        )
    topo = TopoMap()
    samples: list[SapSample] = []
    previous: str | None = None
    for step, viewpoint in enumerate(path):
        try:
            view_index = _arrival_view(graph, previous, viewpoint, episode["heading"])
        except ValueError as exc:
            raise ValueError(f"instruction {episode['instr_id']}: {exc}") from None
        topo.update(viewpoint, graph.position(viewpoint), _observed_candidates(graph, viewpoint, view_index))
        order = topo.node_order()
        images = []
        for vp in order:
            if topo.is_visited(vp):
                images.append({"kind": "panorama", "viewpoint": vp})
            else:
                views = [[src, idx] for src, idx in topo.candidate_views(vp)]
                images.append({"kind": "views", "viewpoint": vp, "views": views})
        distances = topo.distance_matrix(order)  # (N, N) metres
        if step + 1 < len(path):
            label_vp: str | None = path[step + 1]
            if label_vp not in topo:
                raise ValueError(
                    f"instruction {episode['instr_id']}: next ground-truth viewpoint {label_vp} at step {step} "
                    "was not observed (not a candidate of the current viewpoint)"
                )
            label_id = order.index(label_vp) + 1
        else:
            label_vp, label_id = None, STOP_NODE_ID
        samples.append(SapSample(
            instr_id=episode["instr_id"],
            source=source_name,
            scan=episode["scan"],
            step=step,
            instruction=episode["instruction"],
            viewpoint=viewpoint,
            graph=topo.to_dict(),
            node_order=order,
            node_images=images,
            node_distances=[[_round(x, decimals) for x in row] for row in distances.tolist()],
            label_viewpoint=label_vp,
            label_node_id=label_id,
        ))
        previous = viewpoint
    return samples


def grounding_sample(episode: dict, boxes, source_name: str) -> GroundingSample | None:
    """The grounding sample of one instruction of a grounding dataset, or None when its target
    (``episode["obj_id"]``) is not among the objects visible from its last ground-truth viewpoint.

    The candidates are every object ``boxes.visible`` lists there (the boxes file's order), each
    shown by its largest sighting: the view and box that ``grounding.object_image`` crops at
    training time.
    """
    path = episode["path"]
    visible = boxes.visible(episode["scan"], path[-1])
    target = str(episode["obj_id"])
    if target not in visible:
        return None
    objects = []
    for obj_id, obj in visible.items():
        sighting = obj.largest_sighting()
        objects.append({"obj_id": obj_id, "view_index": sighting.view_index, "box": list(sighting.box)})
    return GroundingSample(instr_id=episode["instr_id"], source=source_name, scan=episode["scan"],
                           step=len(path) - 1, instruction=episode["instruction"], viewpoint=path[-1],
                           objects=objects, target_obj_id=target)


# --------------------------------------------------------------------------- the build
def _manifest(config: SapBuildConfig, sources_meta: list[dict], report: SapBuildReport | None) -> dict:
    manifest = {
        "format": SAP_FORMAT,
        "version": SAP_FORMAT_VERSION,
        "status": STATUS_IN_PROGRESS if report is None else STATUS_COMPLETE,
        "config": config.to_json_dict(),
        "config_hash": config.config_hash(),
        "sources": sources_meta,
    }
    if report is not None:
        manifest["counts"] = {
            "instructions": report.instructions,
            "samples": report.samples,
            "stop_samples": report.stop_samples,
            "max_nodes": report.max_nodes,
            "per_source": report.per_source,
        }
        if config.grounding:  # R2R / R4R manifests keep the keys they always had
            manifest["counts"].update(grounding_samples=report.grounding_samples,
                                      grounding_skipped=report.grounding_skipped, max_objects=report.max_objects)
    return manifest


def _truncate_to_complete(samples_path: Path, expected_steps: Iterator[tuple[str, int]]) -> int:
    """Keep only whole instructions already in ``samples_path``; returns how many were kept.

    ``expected_steps`` yields ``(instr_id, n_samples)`` in build order. A partial last line or a
    partially written instruction (the process was killed mid-write) is cut off.
    """
    if not samples_path.exists():
        return 0
    kept_bytes = 0
    kept = 0
    with open(samples_path, "rb") as fh:
        for instr_id, n in expected_steps:
            lines = []
            for _ in range(n):
                line = fh.readline()
                if not line.endswith(b"\n"):
                    break
                lines.append(line)
            if len(lines) < n:
                break
            for line in (lines[0], lines[-1]):
                got = json.loads(line).get("instr_id")
                if got != instr_id:
                    raise ValueError(
                        f"{samples_path}: expected samples of {instr_id} at instruction #{kept}, found {got!r}; "
                        "the folder holds a different build (use a fresh --output)"
                    )
            kept_bytes += sum(len(line) for line in lines)
            kept += 1
    with open(samples_path, "r+b") as fh:
        fh.truncate(kept_bytes)
    return kept


def build_sap(config: SapBuildConfig, output: str | os.PathLike,
              progress: Callable[[int, int], None] | None = None) -> SapBuildReport:
    """Write ``output/samples.jsonl`` and ``output/manifest.json``; resumes a partial build.

    ``progress(done, total)`` is called after every instruction (e.g. to drive a tqdm bar).
    Raises ValueError when ``output`` holds a build with another config or other source files;
    the folder is checked and locked by :func:`.run_folder.open_run_folder` (a second build into
    it is refused with the holder's PID; a non-empty folder that is not a SAP build is refused).
    """
    t0 = time.perf_counter()
    # every source (and a grounding dataset's boxes) read and validated before anything is written
    loaded = [(_source_episodes(s), _source_boxes(s), s) for s in config.sources]
    for (episodes, _), _, source in loaded:
        short = next((ep for ep in episodes if len(ep["path"]) < 2), None)
        if short is not None:  # refused before the output folder is made
            raise ValueError(f"{source.annotations}: instruction {short['instr_id']}: ground-truth path has "
                             f"{len(short['path'])} viewpoint(s); SAP needs full paths (a test split has none)")
    with open_run_folder(output, RUN_KIND, (MANIFEST_FILENAME, SAMPLES_FILENAME)) as folder:
        return _build_into(config, folder.path, loaded, progress, t0)


@dataclass
class _Instruction:
    """One instruction to build: its episode, graphs, source, and its grounding sample (if any)."""

    episode: dict
    connectivity: Connectivity
    source: str
    grounding: GroundingSample | None
    skipped: bool
    """A grounding-dataset instruction whose target is not visible from its last viewpoint."""

    @property
    def lines(self) -> int:
        return len(self.episode["path"]) + (self.grounding is not None)


def _source_meta(episodes: list[dict], source: SapSource) -> dict:
    meta = {
        "name": source.name,
        "annotations": str(source.annotations),
        "annotations_sha256": _sha256_file(source.annotations),
        "connectivity": str(source.data_dir / CONNECTIVITY_DIRNAME),
        "connectivity_sha256": _connectivity_hash(source.data_dir, [e["scan"] for e in episodes]),
        "instructions": len(episodes),
    }
    if source.split is not None:  # files besides the annotations that the samples depend on (REVERIE's boxes)
        extra = get_dataset(source.dataset).data_files(source.data_dir, source.split)
        others = [p for p in extra if Path(p) != Path(source.annotations)]
        if others:
            meta["data_files"] = [{"path": str(p), "sha256": _sha256_file(Path(p))} for p in others]
    return meta


def _count(report: SapBuildReport, item: _Instruction, navigation: int, max_nodes: int) -> None:
    report.instructions += 1
    report.samples += navigation + (item.grounding is not None)
    report.stop_samples += 1
    report.per_source[item.source] += navigation + (item.grounding is not None)
    report.max_nodes = max(report.max_nodes, max_nodes)
    if item.grounding is not None:
        report.grounding_samples += 1
        report.max_objects = max(report.max_objects, len(item.grounding.objects))
    report.grounding_skipped += item.skipped


def _build_into(config: SapBuildConfig, out: Path, loaded: list, progress: Callable[[int, int], None] | None,
                t0: float) -> SapBuildReport:
    """The build of :func:`build_sap` into the locked folder ``out``."""
    sources_meta = [_source_meta(episodes, source) for (episodes, _), _, source in loaded]
    work: list[_Instruction] = []
    for (episodes, conn), boxes, source in loaded:
        for ep in episodes:
            grounded = boxes is not None and "obj_id" in ep
            sample = grounding_sample(ep, boxes, source.name) if grounded else None
            work.append(_Instruction(ep, conn, source.name, sample, grounded and sample is None))
    if config.max_instructions is not None:
        work = work[: config.max_instructions]

    manifest_path = out / MANIFEST_FILENAME
    samples_path = out / SAMPLES_FILENAME
    fresh = _manifest(config, sources_meta, None)
    if manifest_path.exists():
        try:
            old = json.loads(manifest_path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"{manifest_path}: not a valid manifest ({exc}); use a fresh --output folder") from None
        if not isinstance(old, dict):
            raise ValueError(f"{manifest_path}: not a valid manifest (not an object); use a fresh --output folder")
        for key in ("format", "version", "config_hash", "sources"):
            if old.get(key) != fresh[key]:
                raise ValueError(
                    f"{manifest_path}: existing build differs in {key!r} from this one; "
                    "use a fresh --output folder (or delete the old one)"
                )
    elif samples_path.exists():
        raise ValueError(f"{samples_path} exists without {MANIFEST_FILENAME}; use a fresh --output folder")
    write_json_atomic(manifest_path, fresh, sort_keys=True)

    report = SapBuildReport(per_source={s.name: 0 for s in config.sources})
    kept = _truncate_to_complete(samples_path, ((item.episode["instr_id"], item.lines) for item in work))
    report.resumed_instructions = kept
    resumed_nodes = 0
    if kept:  # counts of the resumed part (cheap: no replay needed)
        with open(samples_path, encoding="utf-8") as fh:
            for line in fh:
                resumed_nodes = max(resumed_nodes, len(json.loads(line).get("node_order", ())))
    for item in work[:kept]:
        _count(report, item, len(item.episode["path"]), resumed_nodes)
    with open(samples_path, "a", encoding="utf-8", newline="\n") as fh:
        for i, item in enumerate(work[kept:], start=kept):
            ep = item.episode
            samples = replay_episode(ep, item.connectivity.graph(ep["scan"]), item.source, config.distance_decimals)
            lines = [s.to_json() for s in samples]
            if item.grounding is not None:
                lines.append(item.grounding.to_json())
            fh.write("".join(line + "\n" for line in lines))
            fh.flush()
            _count(report, item, len(samples), max(len(s.node_order) for s in samples))
            if progress is not None:
                progress(i + 1, len(work))
    write_json_atomic(manifest_path, _manifest(config, sources_meta, report), sort_keys=True)
    report.seconds = time.perf_counter() - t0
    return report
