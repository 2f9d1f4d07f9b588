"""R2R leaderboard submission: writer and validator.

The file is a JSON list of ``{"instr_id": "<path_id>_<k>", "trajectory": [[viewpoint, heading,
elevation], ...]}``: flattened, starting at the start viewpoint, each change of viewpoint along a
navigation-graph edge, every instruction of the split present exactly once. The validator stops at
the first bad entry and names it (list position, ``instr_id``, triple position), because a
leaderboard rejection only says "invalid".
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from tagavlm_plugin.errors import read_json_file

from .connectivity import Connectivity, ScanGraph
from .run_folder import write_json_atomic

TRIPLE_LEN = 3


class SubmissionError(ValueError):
    """A submission is malformed; the message names the first bad entry."""


def build_submission(results: Iterable) -> list[dict]:
    """Submission entries from runner :class:`EpisodeResult` objects (or ``results.jsonl`` records,
    dicts with ``instr_id`` and ``submission``)."""
    out = []
    for r in results:
        instr_id = r["instr_id"] if isinstance(r, dict) else r.instr_id
        triples = r["submission"] if isinstance(r, dict) else r.submission
        out.append({"instr_id": instr_id, "trajectory": [list(t) for t in triples]})
    return out


def write_submission(path: str | Path, entries: Sequence[dict], episodes: Sequence[dict] | None = None,
                     connectivity: Connectivity | None = None, require_all: bool = True) -> Path:
    """Write ``entries`` as indented JSON (atomically; ``tagavlm eval``'s ``submit_{split}.json``),
    validating them first when ``episodes`` and ``connectivity`` are given."""
    if episodes is not None and connectivity is not None:
        validate_submission(entries, episodes, connectivity, require_all=require_all)
    path = Path(path)
    write_json_atomic(path, list(entries))
    return path


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_walk(viewpoints: Sequence[object], start: str, graph: ScanGraph, where: str,
               label: str = "trajectory") -> None:
    """Raise :class:`SubmissionError` unless ``viewpoints`` is a trajectory the official R2R evaluation
    scores: it starts at the episode's ``start``, every entry is an included viewpoint of the scan, and
    every change of viewpoint is an edge of its navigation graph (no teleports). ``where`` and
    ``label[k]`` name the entry and the position in messages. Every reader of predictions (the
    leaderboard validator, ``tagavlm compare``'s four readers, the fold of an eval's records) checks
    trajectories with this."""
    if not viewpoints:
        raise SubmissionError(f"{where}: {label} is empty (it must start at the start viewpoint {start})")
    prev = None
    for k, vp in enumerate(viewpoints):
        at = f"{where}, {label}[{k}]"
        if not isinstance(vp, str) or vp not in graph:
            raise SubmissionError(f"{at}: {vp!r} is not an included viewpoint of scan {graph.scan}")
        if k == 0 and vp != start:
            raise SubmissionError(f"{at}: trajectory must start at the start viewpoint {start}, got {vp}")
        if prev is not None and vp != prev and not graph.is_edge(prev, vp):
            raise SubmissionError(f"{at}: move {prev} -> {vp} is not an edge of the navigation graph")
        prev = vp


def validate_submission(data: object, episodes: Sequence[dict], connectivity: Connectivity,
                        require_all: bool = True) -> None:
    """Raise :class:`SubmissionError` naming the first bad entry of ``data`` (a parsed submission).

    ``episodes`` are the split's episode dicts (``instr_id``, ``scan``, ``path``); with
    ``require_all`` every one of them must appear.
    """
    by_id = {item["instr_id"]: item for item in episodes}
    if not isinstance(data, list):
        raise SubmissionError(f"submission must be a JSON list, got {type(data).__name__}")
    seen: set[str] = set()
    for n, entry in enumerate(data):
        where = f"entry {n}"
        if not isinstance(entry, dict):
            raise SubmissionError(
                f"{where}: expected an object with instr_id and trajectory, got {type(entry).__name__}"
            )
        for key in ("instr_id", "trajectory"):
            if key not in entry:
                raise SubmissionError(f"{where}: missing {key!r}")
        instr_id = entry["instr_id"]
        if not isinstance(instr_id, str):
            raise SubmissionError(f"{where}: instr_id must be a string like '4332_0', got {instr_id!r}")
        where = f"entry {n} (instr_id {instr_id})"
        if instr_id not in by_id:
            raise SubmissionError(f"{where}: unknown instr_id, not an episode of this split")
        if instr_id in seen:
            raise SubmissionError(f"{where}: duplicate instr_id")
        seen.add(instr_id)
        item = by_id[instr_id]
        graph = connectivity.graph(item["scan"])
        trajectory = entry["trajectory"]
        if not isinstance(trajectory, list) or not trajectory:
            raise SubmissionError(f"{where}: trajectory must be a non-empty list of [viewpoint, heading, elevation]")
        for k, triple in enumerate(trajectory):
            at = f"{where}, trajectory[{k}]"
            if not isinstance(triple, (list, tuple)) or len(triple) != TRIPLE_LEN:
                raise SubmissionError(f"{at}: expected [viewpoint, heading, elevation], got {triple!r}")
            vp, heading, elevation = triple
            if not isinstance(vp, str) or vp not in graph:
                raise SubmissionError(f"{at}: {vp!r} is not an included viewpoint of scan {item['scan']}")
            if not _is_number(heading) or not _is_number(elevation):
                raise SubmissionError(
                    f"{at}: heading and elevation must be finite numbers, got {heading!r}, {elevation!r}"
                )
        check_walk([triple[0] for triple in trajectory], item["path"][0], graph, where)
    if require_all:
        for item in episodes:
            if item["instr_id"] not in seen:
                raise SubmissionError(
                    f"instr_id {item['instr_id']} is missing "
                    f"({len(by_id) - len(seen)} of {len(by_id)} episodes missing)"
                )


def validate_submission_file(path: str | Path, episodes: Sequence[dict], connectivity: Connectivity,
                             require_all: bool = True) -> None:
    """:func:`validate_submission` on a file; invalid JSON names the file."""
    path = Path(path)
    if not path.is_file():
        raise SubmissionError(f"submission file not found: {path}")
    data = read_json_file(path, "submission", SubmissionError)
    try:
        validate_submission(data, episodes, connectivity, require_all)
    except SubmissionError as exc:
        raise SubmissionError(f"{path}: {exc}") from None
