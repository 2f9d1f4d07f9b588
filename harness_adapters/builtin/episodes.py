"""R2R annotations → one episode per instruction, as DUET's ``construct_instrs`` builds them.

``{data_dir}/r2r/R2R_{split}.json`` (or DUET's ``R2R_{split}_enc.json``, which adds
``instr_encodings``) holds one item per path with three instructions; each becomes an episode with
``instr_id = "{path_id}_{k}"``. Items keep DUET's keys (``scan``, ``path``, ``heading``,
``instruction``, ``instr_encoding``, ``path_id``, ``distance``) so that DUET-style code can read
``env.data`` unchanged. The test split has no ``distance`` and only the start in ``path``.

:func:`load_episodes_file` reads any file in this format wherever it lives (augmentation files such
as ScaleVLN/HM3D, with their own connectivity, included); :func:`load_episodes` is that reader on
a split's file, so every source goes through one parsing and validation path.

The start heading is stored raw (as in the file); the simulator snaps it to the nearest 30 degree
view like MatterSim's discretised mode, and :func:`to_agent_episode` gives agents that snapped
heading, which is what they actually face.
"""
from __future__ import annotations

import math
from pathlib import Path

import networkx as nx

from tagavlm_plugin.agent_api import Episode
from tagavlm_plugin.constants import VIEW_STEP_RAD, VIEWS_PER_ROW

from .connectivity import Connectivity, is_safe_id, read_json_list

R2R_DIRNAME = "r2r"
R2R_FILE = "R2R_{split}.json"
REQUIRED_ITEM_KEYS = ("scan", "path_id", "path", "heading", "instructions")
MAX_PROBLEMS_SHOWN = 20
"""Problems an :class:`AnnotationError` message lists before it gives the count of the rest."""


def snap_heading(heading: float) -> tuple[float, int]:
    """MatterSim's discretised heading: round half away from zero to 30 degrees, in [0, 2pi).

    Returns ``(heading, column)`` with ``heading == column * 30 deg``.
    """
    steps = heading / VIEW_STEP_RAD
    col = int(math.floor(abs(steps) + 0.5)) * (1 if steps >= 0 else -1)
    col %= VIEWS_PER_ROW
    return col * VIEW_STEP_RAD, col


def r2r_dir(data_dir: str | Path) -> Path:
    return Path(data_dir) / R2R_DIRNAME


def annotation_splits(folder: Path, prefix: str) -> list[str]:
    """Splits with a ``{prefix}_{split}.json`` (or DUET's ``{prefix}_{split}_enc.json``) in ``folder``."""
    if not folder.is_dir():
        return []
    names = set()
    for path in folder.glob(f"{prefix}_*.json"):
        stem = path.name[len(prefix) + 1:-len(".json")]
        names.add(stem[:-len("_enc")] if stem.endswith("_enc") else stem)
    return sorted(names)


def check_split_name(split: object) -> str:
    """``split``, refused (ValueError) unless it is an id of letters, digits, '_' and '-': it becomes a file name."""
    if not isinstance(split, str) or not is_safe_id(split):
        raise ValueError(f"split {split!r}: a split name is letters, digits, '_' and '-' (it names a file)")
    return split


def find_annotation_file(folder: Path, prefix: str, split: str) -> Path | None:
    """``folder/{prefix}_{split}_enc.json`` (DUET's, preferred) or ``{prefix}_{split}.json``; None when neither is.
    A split that is not a safe id is refused (:func:`check_split_name`)."""
    check_split_name(split)
    for name in (f"{prefix}_{split}_enc.json", f"{prefix}_{split}.json"):
        if (folder / name).is_file():
            return folder / name
    return None


def available_splits(data_dir: str | Path) -> list[str]:
    """Splits with an annotation file under ``{data_dir}/r2r`` (``R2R_{split}.json`` or ``_enc``)."""
    return annotation_splits(r2r_dir(data_dir), "R2R")


def split_file(data_dir: str | Path, split: str) -> Path:
    """The annotation file of ``split``, preferring DUET's ``_enc`` variant when both exist."""
    folder = r2r_dir(data_dir)
    path = find_annotation_file(folder, "R2R", split)
    if path is not None:
        return path
    known = available_splits(data_dir)
    raise ValueError(
        f"unknown split {split!r}: no {folder / R2R_FILE.format(split=split)}"
        + (f" (available: {', '.join(known)})" if known else f" and no R2R files in {folder}")
    )


class AnnotationError(ValueError):
    """An annotation file has problems; ``problems`` lists every one (the message the first few)."""

    def __init__(self, source: str | Path, problems: list[str]) -> None:
        self.source = Path(source)
        self.problems = list(problems)
        shown = "; ".join(self.problems[:MAX_PROBLEMS_SHOWN])
        more = len(self.problems) - MAX_PROBLEMS_SHOWN
        head = f"{source}: " if len(self.problems) == 1 else f"{source}: {len(self.problems)} problems: "
        super().__init__(head + shown + (f"; ... and {more} more" if more > 0 else ""))


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _snaps(heading: float) -> bool:
    """Whether :func:`snap_heading` (what the simulator does with it) can use ``heading``: validation
    covers every value the run uses, so 1e308 (finite, but inf in view steps) is refused up front."""
    try:
        snap_heading(float(heading))
    except (OverflowError, ValueError):
        return False
    return True


def item_problems(item: object, n: int) -> list[str]:
    """Every problem of one R2R-format annotation item (``n``: its position), each naming the entry and the field."""
    if not isinstance(item, dict):
        return [f"item #{n} is a {type(item).__name__}, expected an object"]
    missing = [k for k in REQUIRED_ITEM_KEYS if k not in item]
    if missing:
        return [f"item #{n} has no " + ", ".join(repr(k) for k in missing)]
    path_id = item["path_id"]
    if isinstance(path_id, bool) or not isinstance(path_id, (int, str)) or not is_safe_id(str(path_id)):
        return [f"item #{n}: 'path_id' must be an integer or an id of letters, digits, '_' and '-', got {path_id!r}"]
    where = f"path_id {path_id}"
    problems = []
    if not isinstance(item["scan"], str) or not is_safe_id(item["scan"]):
        problems.append(f"{where}: 'scan' must be a scan id of letters, digits, '_' and '-', got {item['scan']!r}")
    path = item["path"]
    if not isinstance(path, list) or not path:
        problems.append(f"{where}: 'path' must be a non-empty list of viewpoint ids, got {path!r}")
    else:
        for k, vp in enumerate(path):
            if not isinstance(vp, str) or not is_safe_id(vp):
                problems.append(f"{where}: 'path'[{k}] must be a viewpoint id of letters, digits, '_' and '-', "
                                f"got {vp!r}")
        if len(path) == 1 and "distance" in item:
            problems.append(f"{where}: 'path' has only the start viewpoint but the item has a 'distance' "
                            "(a ground-truth path needs a start and a goal)")
    if not _is_number(item["heading"]):
        problems.append(f"{where}: 'heading' must be a finite number, got {item['heading']!r}")
    elif not _snaps(item["heading"]):
        problems.append(f"{where}: 'heading' {item['heading']!r} is too large to snap to a view "
                        "(a heading is an angle in radians)")
    if "distance" in item and not (_is_number(item["distance"]) and item["distance"] >= 0):
        problems.append(f"{where}: 'distance' must be a finite number >= 0, got {item['distance']!r}")
    instructions = item["instructions"]
    if not isinstance(instructions, list) or not instructions:
        problems.append(f"{where}: 'instructions' must be a non-empty list of strings, got {instructions!r:.80}")
    else:
        for k, text in enumerate(instructions):
            if not isinstance(text, str) or not text.strip():
                problems.append(f"{where}: 'instructions'[{k}] must be a non-empty string, got {text!r:.80}")
        encodings = item.get("instr_encodings")
        if encodings is not None and (not isinstance(encodings, list) or len(encodings) != len(instructions)):
            problems.append(f"{where}: 'instr_encodings' must be a list with one entry per instruction "
                            f"({len(instructions)})")
    return problems


def load_episodes_file(path: str | Path, connectivity: Connectivity | None = None,
                       allow_non_walk_gt: bool = False) -> list[dict]:
    """DUET-style episode dicts of one R2R-format annotation file, one per instruction, in file order.

    The file may live anywhere (an R2R split, an augmentation file such as ScaleVLN/HM3D with its
    own connectivity); :func:`load_episodes` is this on ``split_file(data_dir, split)``. The
    whole file is validated before anything runs, and every problem is reported at once in one
    :class:`AnnotationError` naming the file, each entry (``item #n`` or its ``path_id``) and its
    field: a non-empty list of items; ``scan``, ``path_id`` and viewpoint ids of the form
    ``[A-Za-z0-9_-]+`` (they become file paths); a non-empty ``path`` (two or more viewpoints
    when the item has a ``distance``); a finite ``heading``; ``instructions`` a non-empty list of
    non-empty strings; unique ``path_id``s. With ``connectivity`` the graphs are then checked as
    in :func:`check_episodes`.
    """
    path = Path(path)
    items = read_json_list(path, "paths")
    if not items:
        raise AnnotationError(path, ["the file holds no paths (an empty split cannot be evaluated)"])
    problems: list[str] = []
    first_item: dict[str, int] = {}
    episodes: list[dict] = []
    for n, item in enumerate(items):
        found = item_problems(item, n)
        problems += found
        if isinstance(item, dict) and "path_id" in item and not isinstance(item["path_id"], (dict, list)):
            key = str(item["path_id"])
            if key in first_item:
                problems.append(f"item #{n}: 'path_id' {item['path_id']!r} repeats item #{first_item[key]} "
                                "(instr_ids would collide)")
            else:
                first_item[key] = n
        if found:
            continue
        encodings = item.get("instr_encodings")
        for k, instruction in enumerate(item["instructions"]):
            episode = {
                "instr_id": f"{item['path_id']}_{k}",
                "scan": item["scan"],
                "path_id": item["path_id"],
                "path": list(item["path"]),
                "heading": float(item["heading"]),
                "instruction": instruction,
            }
            if "distance" in item:
                episode["distance"] = item["distance"]
            if encodings is not None:
                episode["instr_encoding"] = encodings[k]
            episodes.append(episode)
    if problems:
        raise AnnotationError(path, problems)
    if connectivity is not None:
        check_episodes(episodes, connectivity, path, allow_non_walk_gt)
    return episodes


def check_episodes(episodes: list[dict], connectivity: Connectivity, source: str | Path,
                   allow_non_walk_gt: bool = False) -> None:
    """Raise :class:`AnnotationError` listing every episode whose scan or path does not fit ``connectivity``.

    A separate step so that a caller can first read a file (:func:`load_episodes_file` without
    connectivity), build a :class:`Connectivity` restricted to the scans it names (an
    augmentation connectivity folder need not have ``scans.txt``), then check. Checked per path
    (once, not per instruction): the scan is known, every viewpoint is an included viewpoint,
    each step is a graph edge (R2R's ground truths are all walks; ``allow_non_walk_gt`` accepts
    other paths) and the goal is reachable from the start (else no metric is defined). Each
    problem names ``source`` (the annotation file), the ``path_id``, the field and the value.
    """
    problems: list[str] = []
    seen: set[str] = set()
    for episode in episodes:
        key = str(episode["path_id"])
        if key in seen:
            continue
        seen.add(key)
        where = f"path_id {episode['path_id']}"
        try:
            graph = connectivity.graph(episode["scan"])
        except (ValueError, FileNotFoundError) as exc:
            problems.append(f"{where}: {exc}")
            continue
        path = episode["path"]
        unknown = [vp for vp in path if vp not in graph]
        for vp in unknown:
            problems.append(f"{where}: viewpoint {vp!r} is not an included viewpoint of scan {episode['scan']}")
        if unknown or len(path) < 2:
            continue
        if not allow_non_walk_gt:
            for k, (a, b) in enumerate(zip(path[:-1], path[1:])):
                if a != b and not graph.is_edge(a, b):
                    problems.append(f"{where}: 'path' step {k} {a} -> {b} is not an edge of the navigation graph of "
                                    f"scan {episode['scan']} (a ground truth must be a walk; pass "
                                    "--allow-non-walk-gt to score such paths)")
        elif not nx.has_path(graph.graph, path[0], path[-1]):
            problems.append(f"{where}: the goal {path[-1]} is not reachable from the start {path[0]} "
                            f"on the navigation graph of scan {episode['scan']}")
    if problems:
        raise AnnotationError(source, problems)


def load_episodes(data_dir: str | Path, split: str, connectivity: Connectivity | None = None,
                  allow_non_walk_gt: bool = False) -> list[dict]:
    """DUET-style episode dicts of ``split``, one per instruction, in file order.

    Reads :func:`split_file` with :func:`load_episodes_file`; with ``connectivity`` every scan and
    path is checked (:func:`check_episodes`), and the problems raise :class:`AnnotationError`
    naming the file, each ``path_id`` and the value.
    """
    return load_episodes_file(split_file(data_dir, split), connectivity, allow_non_walk_gt)


def to_agent_episode(item: dict) -> Episode:
    """What an agent may know at the start: no path, no goal; the heading as snapped by the sim."""
    heading, _ = snap_heading(item["heading"])
    return Episode(instr_id=item["instr_id"], scan=item["scan"], start_viewpoint=item["path"][0],
                   heading=heading, instruction=item["instruction"])
