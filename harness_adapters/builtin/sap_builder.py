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
(``candidates.make_candidates``, DUET's closed form); the sample format and everything downstream
are harness-independent (``tagavlm_plugin.training``).

Streaming and resumable: instructions are processed in source order and each one's samples are
appended in one write and flushed. A rerun into the same folder checks the config and source
hashes, drops a partially written instruction, and continues; the finished folder is
byte-identical to an uninterrupted build (no timestamps in the manifest).

    tagavlm build-sap --data-dir $DATA --split train --output data/sap/r2r_train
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
    SapSample,
)

from .candidates import make_candidates
from .connectivity import CONNECTIVITY_DIRNAME, CONNECTIVITY_SUFFIX, Connectivity
from .episodes import check_episodes, load_episodes_file, snap_heading, split_file
from .run_folder import open_run_folder, write_json_atomic

STATUS_IN_PROGRESS = "in_progress"
STATUS_COMPLETE = "complete"
HASH_CHUNK_BYTES = 1 << 20
RUN_KIND = "build-sap"


@dataclass(frozen=True)
class SapSource:
    """One annotation file (R2R format) and the connectivity its scans live in."""

    name: str
    """Short name stored in every sample's ``source`` (``r2r_train``, ``aug0``...)."""
    annotations: Path
    """An ``R2R_*.json``-format file: ``[{scan, path_id, path, heading, instructions}, ...]``."""
    data_dir: Path
    """Folder holding ``connectivity/`` with ``{scan}_connectivity.json`` for the file's scans."""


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
        return json.loads(json.dumps(asdict(self), default=str))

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
def r2r_split_source(data_dir: str | os.PathLike, split: str) -> SapSource:
    """The R2R split ``split`` of a data dir (a folder with ``r2r/`` and ``connectivity/``)."""
    return SapSource(name=f"r2r_{split}", annotations=split_file(data_dir, split), data_dir=Path(data_dir))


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

    Parsed and checked by the harness's one R2R reader (``episodes.load_episodes_file``). The
    connectivity is restricted to the scans the file names, because an augmentation folder need
    not have a ``scans.txt``; so the file is read first and checked against it afterwards.
    """
    episodes = load_episodes_file(source.annotations)
    connectivity = Connectivity(source.data_dir, scans=sorted({ep["scan"] for ep in episodes}))
    check_episodes(episodes, connectivity, source.annotations)
    return episodes, connectivity


# --------------------------------------------------------------------------- replay
def _arrival_view(graph, previous: str | None, viewpoint: str, start_heading: float) -> int:
    """The view the agent faces on arrival: the start heading at step 0 (horizon row), else the
    view (``pointId``) in which ``viewpoint`` was seen from ``previous`` (DUET's teleport rule)."""
    if previous is None:
        _, col = snap_heading(start_heading)
        return HORIZON_ROW * VIEWS_PER_ROW + col
    for cand in make_candidates(graph, previous, HORIZON_ROW * VIEWS_PER_ROW):
        if cand["viewpointId"] == viewpoint:
            return int(cand["pointId"])
    raise ValueError(f"scan {graph.scan}: ground-truth hop {previous} -> {viewpoint} is not a navigation-graph edge")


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
        candidates = make_candidates(graph, viewpoint, view_index)
        topo.update(
            viewpoint,
            graph.position(viewpoint),
            [CandidateObs(c["viewpointId"], c["position"], int(c["pointId"])) for c in candidates],
        )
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
    loaded = [(_source_episodes(s), s) for s in config.sources]  # every source validated before writing
    with open_run_folder(output, RUN_KIND, (MANIFEST_FILENAME, SAMPLES_FILENAME)) as folder:
        return _build_into(config, folder.path, loaded, progress, t0)


def _build_into(config: SapBuildConfig, out: Path, loaded: list[tuple[tuple[list[dict], Connectivity], SapSource]],
                progress: Callable[[int, int], None] | None, t0: float) -> SapBuildReport:
    """The build of :func:`build_sap` into the locked folder ``out``."""
    sources_meta = []
    for (episodes, _), source in loaded:
        sources_meta.append({
            "name": source.name,
            "annotations": str(source.annotations),
            "annotations_sha256": _sha256_file(source.annotations),
            "connectivity": str(source.data_dir / CONNECTIVITY_DIRNAME),
            "connectivity_sha256": _connectivity_hash(source.data_dir, [e["scan"] for e in episodes]),
            "instructions": len(episodes),
        })
    work = [(ep, conn, src.name) for (episodes, conn), src in loaded for ep in episodes]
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
    kept = _truncate_to_complete(samples_path, ((ep["instr_id"], len(ep["path"])) for ep, _, _ in work))
    report.resumed_instructions = kept
    for ep, _, name in work[:kept]:  # counts of the resumed part (cheap: no replay needed)
        report.instructions += 1
        report.samples += len(ep["path"])
        report.stop_samples += 1
        report.per_source[name] += len(ep["path"])
    if kept:
        with open(samples_path, encoding="utf-8") as fh:
            for line in fh:
                report.max_nodes = max(report.max_nodes, len(json.loads(line)["node_order"]))
    with open(samples_path, "a", encoding="utf-8", newline="\n") as fh:
        for i, (ep, conn, name) in enumerate(work[kept:], start=kept):
            samples = replay_episode(ep, conn.graph(ep["scan"]), name, config.distance_decimals)
            fh.write("".join(s.to_json() + "\n" for s in samples))
            fh.flush()
            report.instructions += 1
            report.samples += len(samples)
            report.stop_samples += sum(s.is_stop for s in samples)
            report.per_source[name] += len(samples)
            report.max_nodes = max(report.max_nodes, max(len(s.node_order) for s in samples))
            if progress is not None:
                progress(i + 1, len(work))
    write_json_atomic(manifest_path, _manifest(config, sources_meta, report), sort_keys=True)
    report.seconds = time.perf_counter() - t0
    return report
