"""REVERIE (Qi et al. 2020): remote object grounding on the R2R graphs — annotations, boxes, metrics.

Data (``{data_dir}/reverie/``): ``REVERIE_{split}.json`` items ``{id, path_id, scan, path, heading,
objId, instructions, ...}`` (test: no ``objId`` / ``path_id``, only the start in ``path``) and
``BBoxes.json``: ``{"{scan}_{vp}": {objId: {"name", "visible_pos": [view indices], "bbox2d": [[x, y,
w, h] per visible view]}}}``, boxes in the 640 x 480 discrete views.

As DUET's ``reverie/data_utils.py`` and ``reverie/env.py``:

- an instruction's id is ``{path_id}_{objId}_{j}`` (test: ``{id}_{j}``);
- the goal viewpoints of an object are the viewpoints whose boxes list it with a non-empty
  ``visible_pos`` (``load_obj2vps``), in the order of the boxes file;
- per episode (``_eval_item``): ``success`` = the last viewpoint is a goal viewpoint,
  ``oracle_success`` = any viewpoint of the path is, ``spl`` = success x L_G / max(TL, L_G, 0.01)
  with L_G the ground-truth path length, ``rgs`` = ``str(predicted object) == str(target)``,
  ``rgspl`` = rgs x the same SPL weight; plus ``action_steps``, ``trajectory_steps``,
  ``trajectory_lengths``; the averages (``eval_metrics``) with rates x100.

Every file is validated whole before anything runs, and a problem names the file and the item: an
id that is not ``[A-Za-z0-9_-]+`` (ids become paths), a box outside the view, a ``visible_pos`` and
``bbox2d`` of different lengths, an episode whose object is not in the boxes or is visible from no
viewpoint, or only from viewpoints off the scan's graph.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagavlm_plugin.constants import NUM_VIEWS
from tagavlm_plugin.errors import read_json_file

from ..builtin.connectivity import Connectivity, is_safe_id
from ..builtin.episodes import (
    MAX_PROBLEMS_SHOWN,
    AnnotationError,
    check_episodes,
    check_split_name,
    item_problems,
)
from ..builtin.metrics import PERCENT, SPL_LENGTH_FLOOR_M, Distances, means
from ..builtin.submission import SubmissionError, validate_submission
from .base import Dataset, register_dataset

REVERIE_DIRNAME = "reverie"
REVERIE_FILE = "REVERIE_{split}.json"
BBOXES_FILE = "BBoxes.json"
VIEW_WIDTH, VIEW_HEIGHT = 640, 480
"""Size of the discrete views the boxes are given in (MatterSim's, as REVERIE rendered them)."""
NO_OBJECT = -1
"""``predObjId`` of a submission entry whose agent predicted no object (REVERIE's own baseline's value)."""
REVERIE_KEYS = ("action_steps", "steps", "lengths", "sr", "oracle_sr", "spl", "rgs", "rgspl")
"""Aggregate keys of DUET's REVERIE ``eval_metrics`` in its order; the last five are percentages."""


@dataclass(frozen=True)
class Sighting:
    """One view in which an object is visible and its box there (pixels of a 640 x 480 view)."""

    view_index: int
    box: tuple[float, float, float, float]  # x, y, w, h

    @property
    def area(self) -> float:
        return self.box[2] * self.box[3]


@dataclass(frozen=True)
class VisibleObject:
    """An object visible from one viewpoint, with every view that shows it."""

    obj_id: str
    name: str
    sightings: tuple[Sighting, ...]

    def largest_sighting(self) -> Sighting:
        """The view where the box is largest (the first such view on ties): the object's crop."""
        return max(self.sightings, key=lambda s: s.area)


class ObjectBoxes:
    """``BBoxes.json``: the objects visible from each viewpoint and the goal viewpoints of each object."""

    def __init__(self, visible: dict[tuple[str, str], dict[str, VisibleObject]], listed: set[tuple[str, str]],
                 source: Path) -> None:
        self.source = source
        self._visible = visible
        self._listed = listed
        self._goals: dict[tuple[str, str], list[str]] = {}
        for (scan, vp), objects in visible.items():
            for obj_id in objects:
                self._goals.setdefault((scan, obj_id), []).append(vp)

    def visible(self, scan: str, viewpoint: str) -> dict[str, VisibleObject]:
        """Objects visible from ``viewpoint`` (those with a non-empty ``visible_pos``), in file order."""
        return self._visible.get((scan, viewpoint), {})

    def goal_viewpoints(self, scan: str, obj_id: object) -> list[str]:
        """Viewpoints from which ``obj_id`` is visible (DUET's ``obj2vps``); empty when none."""
        return list(self._goals.get((scan, str(obj_id)), ()))

    def is_listed(self, scan: str, obj_id: object) -> bool:
        """Whether the boxes file names ``obj_id`` in ``scan`` at all (visible or not)."""
        return (scan, str(obj_id)) in self._listed


def _box_problem(box: object) -> str | None:
    if not isinstance(box, list) or len(box) != 4:
        return f"expected [x, y, w, h], got {box!r:.60}"
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in box):
        return f"[x, y, w, h] must be finite numbers, got {box!r:.60}"
    x, y, w, h = box
    if w <= 0 or h <= 0:
        return f"box {box} has no area"
    if x < 0 or y < 0 or x + w > VIEW_WIDTH or y + h > VIEW_HEIGHT:
        return f"box {box} lies outside the {VIEW_WIDTH} x {VIEW_HEIGHT} view"
    return None


def _object_problems(where: str, info: object) -> list[str]:
    if not isinstance(info, dict):
        return [f"{where}: expected an object with name, visible_pos and bbox2d, got {type(info).__name__}"]
    missing = [k for k in ("name", "visible_pos", "bbox2d") if k not in info]
    if missing:
        return [f"{where}: no " + ", ".join(repr(k) for k in missing)]
    views, boxes = info["visible_pos"], info["bbox2d"]
    if not isinstance(info["name"], str):
        return [f"{where}: 'name' must be a string, got {info['name']!r:.60}"]
    if not isinstance(views, list) or not isinstance(boxes, list):
        return [f"{where}: 'visible_pos' and 'bbox2d' must be lists"]
    if len(views) != len(boxes):
        return [f"{where}: {len(views)} 'visible_pos' entries but {len(boxes)} 'bbox2d' boxes"]
    problems = []
    for k, (view, box) in enumerate(zip(views, boxes)):
        if isinstance(view, bool) or not isinstance(view, int) or not 0 <= view < NUM_VIEWS:
            problems.append(f"{where}: 'visible_pos'[{k}] must be a view index 0-{NUM_VIEWS - 1}, got {view!r:.40}")
        problem = _box_problem(box)
        if problem:
            problems.append(f"{where}: 'bbox2d'[{k}]: {problem}")
    return problems


def load_object_boxes(path: str | Path) -> ObjectBoxes:
    """Read and validate ``BBoxes.json`` whole (one :class:`AnnotationError` listing every problem)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"REVERIE object boxes not found: {path} (REVERIE's BBoxes.json, as DUET reads it)")
    data = read_json_file(path, "object boxes")
    if not isinstance(data, dict):
        raise AnnotationError(path, ["expected an object keyed by '{scan}_{viewpoint}', "
                                     f"got {type(data).__name__}"])
    problems: list[str] = []
    visible: dict[tuple[str, str], dict[str, VisibleObject]] = {}
    listed: set[tuple[str, str]] = set()
    for key, objects in data.items():
        parts = key.split("_")
        if len(parts) != 2 or not all(is_safe_id(p) for p in parts):
            problems.append(f"key {key!r:.80} is not '{{scan}}_{{viewpoint}}' (two ids of letters, digits and '-')")
            continue
        scan, vp = parts
        if not isinstance(objects, dict):
            problems.append(f"{key}: expected an object keyed by object id, got {type(objects).__name__}")
            continue
        for obj_id, info in objects.items():
            where = f"{key}, object {obj_id!r:.40}"
            if not obj_id.isdigit():
                problems.append(f"{where}: object ids are integers")
                continue
            found = _object_problems(where, info)
            problems += found
            if found:
                continue
            listed.add((scan, obj_id))
            if info["visible_pos"]:
                sightings = tuple(Sighting(v, tuple(float(x) for x in b))
                                  for v, b in zip(info["visible_pos"], info["bbox2d"]))
                visible.setdefault((scan, vp), {})[obj_id] = VisibleObject(obj_id, info["name"], sightings)
        if len(problems) > 10 * MAX_PROBLEMS_SHOWN:  # a wrong file: stop collecting, the message is long enough
            break
    if problems:
        raise AnnotationError(path, problems)
    return ObjectBoxes(visible, listed, path)


def reverie_dir(data_dir: str | Path) -> Path:
    return Path(data_dir) / REVERIE_DIRNAME


def available_splits(data_dir: str | Path) -> list[str]:
    """Splits with a ``REVERIE_{split}.json`` under ``{data_dir}/reverie``."""
    folder = reverie_dir(data_dir)
    return sorted(p.name[len("REVERIE_"):-len(".json")] for p in folder.glob("REVERIE_*.json")) \
        if folder.is_dir() else []


def split_file(data_dir: str | Path, split: str) -> Path:
    """``{data_dir}/reverie/REVERIE_{split}.json``; an unknown split names the available ones."""
    folder = reverie_dir(data_dir)
    path = folder / REVERIE_FILE.format(split=check_split_name(split))
    if path.is_file():
        return path
    known = available_splits(data_dir)
    raise ValueError(f"unknown REVERIE split {split!r}: no {path}"
                     + (f" (available: {', '.join(known)})" if known else f" and no REVERIE files in {folder}"))


def _r2r_view(item: dict) -> dict:
    """The item with R2R's keys (``path_id`` = ``id`` for the test split), for the shared checks."""
    view = dict(item)
    if "path_id" not in view and "id" in view:
        view["path_id"] = view["id"]
    return view


def load_reverie_episodes(path: str | Path, connectivity: Connectivity | None = None,
                          boxes: ObjectBoxes | None = None) -> list[dict]:
    """Episode dicts of a REVERIE annotation file, one per instruction, in file order.

    Each holds ``instr_id``, ``scan``, ``path_id``, ``path``, ``heading``, ``instruction``, and for
    splits with targets ``obj_id`` (a string), ``distance`` and ``goal_viewpoints`` (privileged).
    Items are validated whole as R2R items are (:func:`episodes.item_problems`), then, with
    ``connectivity``, their paths as :func:`episodes.check_episodes` does, and with ``boxes`` their
    targets: listed in the boxes, visible from at least one included viewpoint of the scan's graph.
    """
    path = Path(path)
    items = read_json_file(path, "REVERIE annotations")
    if not isinstance(items, list) or not items:
        raise AnnotationError(path, ["expected a non-empty list of REVERIE items"])
    problems: list[str] = []
    episodes: list[dict] = []
    seen: dict[str, int] = {}
    for n, item in enumerate(items):
        view = _r2r_view(item) if isinstance(item, dict) else item
        found = item_problems(view, n)
        has_target = isinstance(item, dict) and "objId" in item
        if has_target and (isinstance(item["objId"], bool) or not isinstance(item["objId"], (int, str))
                           or not str(item["objId"]).isdigit()):
            found.append(f"item #{n}: 'objId' must be an integer object id, got {item['objId']!r:.40}")
        problems += found
        if found:
            continue
        key = f"{view['path_id']}_{item['objId']}" if has_target else str(view["path_id"])
        if key in seen:
            problems.append(f"item #{n}: {key} repeats item #{seen[key]} (instr_ids would collide)")
            continue
        seen[key] = n
        for j, instruction in enumerate(item["instructions"]):
            episode = {"instr_id": f"{key}_{j}", "scan": item["scan"], "path_id": view["path_id"],
                       "path": list(item["path"]), "heading": float(item["heading"]), "instruction": instruction}
            if has_target:
                episode["obj_id"] = str(item["objId"])
            if "distance" in item:
                episode["distance"] = item["distance"]
            episodes.append(episode)
    if problems:
        raise AnnotationError(path, problems)
    if connectivity is not None:
        check_episodes(episodes, connectivity, path)
    if boxes is not None:
        _attach_goals(episodes, boxes, connectivity, path)
    return episodes


def _attach_goals(episodes: list[dict], boxes: ObjectBoxes, connectivity: Connectivity | None, source: Path) -> None:
    problems: list[str] = []
    for episode in episodes:
        if "obj_id" not in episode:
            continue
        scan, obj = episode["scan"], episode["obj_id"]
        where = f"{episode['instr_id']}: object {obj} of scan {scan}"
        goals = boxes.goal_viewpoints(scan, obj)
        if not boxes.is_listed(scan, obj):
            problems.append(f"{where} is not in {boxes.source}")
        elif not goals:
            problems.append(f"{where} is visible from no viewpoint in {boxes.source} (no goal to reach)")
        elif connectivity is not None and not any(vp in connectivity.graph(scan) for vp in goals):
            # Goals off the graph (excluded sweeps) are kept and never reached; DUET's env would end the run
            # (exit(0) in _get_obs) on such a target. The real files have none on val_seen / val_unseen.
            problems.append(f"{where} is visible only from viewpoints off the navigation graph "
                            f"({', '.join(goals[:3])}{', ...' if len(goals) > 3 else ''})")
        episode["goal_viewpoints"] = goals
    if problems:
        raise AnnotationError(source, problems)


def episode_metrics(distances: Distances, trajectory: Sequence[Sequence[str]], gt_path: Sequence[str],
                    goal_viewpoints: Sequence[str], pred_obj_id: object, target_obj_id: object) -> dict[str, float]:
    """DUET's REVERIE ``_eval_item`` on a nested trajectory ``[[start], [vps...], ...]``.

    ``pred_obj_id`` ``None`` (no object predicted) never grounds the target.
    """
    path = [vp for step in trajectory for vp in step]
    if not path:
        raise ValueError("trajectory is empty: it must start with [start_viewpoint]")
    if path[0] != gt_path[0]:
        raise ValueError(f"trajectory starts at {path[0]!r}, not at the episode start {gt_path[0]!r}")
    if not goal_viewpoints:
        raise ValueError("the target object is visible from no viewpoint: no success is defined")
    goals = set(goal_viewpoints)
    length = float(sum(distances[a][b] for a, b in zip(path[:-1], path[1:])))
    gt_length = float(sum(distances[a][b] for a, b in zip(gt_path[:-1], gt_path[1:])))
    weight = gt_length / max(length, gt_length, SPL_LENGTH_FLOOR_M)
    success = float(path[-1] in goals)
    grounded = float(pred_obj_id is not None and str(pred_obj_id) == str(target_obj_id))
    return {
        "action_steps": len(trajectory) - 1,
        "trajectory_steps": len(path) - 1,
        "trajectory_lengths": length,
        "success": success,
        "oracle_success": float(any(vp in goals for vp in path)),
        "spl": success * weight,
        "rgs": grounded,
        "rgspl": grounded * weight,
    }


def aggregate(per_episode: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """DUET's REVERIE ``eval_metrics`` averages (rates x100), keys in its order."""
    mean = means(per_episode)  # numpy's mean, as DUET averages
    return {
        "action_steps": mean("action_steps"),
        "steps": mean("trajectory_steps"),
        "lengths": mean("trajectory_lengths"),
        "sr": mean("success") * PERCENT,
        "oracle_sr": mean("oracle_success") * PERCENT,
        "spl": mean("spl") * PERCENT,
        "rgs": mean("rgs") * PERCENT,
        "rgspl": mean("rgspl") * PERCENT,
    }


def submission_entry(instr_id: str, triples: Sequence[Sequence], pred_obj_id: object) -> dict:
    """A REVERIE leaderboard entry: the R2R entry plus ``predObjId`` (an int, :data:`NO_OBJECT` for none)."""
    return {"instr_id": instr_id, "trajectory": [list(t) for t in triples],
            "predObjId": NO_OBJECT if pred_obj_id is None else int(pred_obj_id)}


def validate_submission_entries(data: object, episodes: Sequence[dict], connectivity: Connectivity,
                                require_all: bool = True) -> None:
    """The R2R checks (start, every move an edge, every instruction once) plus an integer ``predObjId``."""
    validate_submission(data, episodes, connectivity, require_all=require_all)
    for n, entry in enumerate(data):  # a list of objects with instr_ids: checked just above
        pred = entry.get("predObjId")
        if isinstance(pred, bool) or not isinstance(pred, int) or pred < NO_OBJECT:
            raise SubmissionError(f"entry {n} (instr_id {entry['instr_id']}): 'predObjId' must be an object id "
                                  f"(an integer, {NO_OBJECT} for none), got {pred!r:.40}")


class Reverie(Dataset):
    """REVERIE as DUET runs it (``reverie/main_nav_obj.py``): ``{data_dir}/reverie/REVERIE_{split}.json``
    and ``BBoxes.json``; success = stop at a viewpoint that sees the target, RGS = the predicted object is
    the target (:func:`episode_metrics`); records carry ``pred_obj_id`` (``None``: no prediction, e.g. a
    stop where no object is visible) and the submission ``predObjId``."""

    name = "reverie"
    data_subdir = REVERIE_DIRNAME
    gt_record_keys = ("metrics",)
    grounding = True
    summary_columns = (("TL", "lengths"), ("OSR", "oracle_sr"), ("SR", "sr"), ("SPL", "spl"), ("RGS", "rgs"),
                       ("RGSPL", "rgspl"), ("steps", "action_steps"))

    def __init__(self) -> None:
        self._boxes: dict[tuple[str, int, int], ObjectBoxes] = {}

    def available_splits(self, data_dir: Path) -> list[str]:
        return available_splits(data_dir)

    def annotation_file(self, data_dir: Path, split: str) -> Path:
        return split_file(data_dir, split)

    def boxes_file(self, data_dir: Path) -> Path:
        return reverie_dir(data_dir) / BBOXES_FILE

    def data_files(self, data_dir: Path, split: str) -> list[Path]:
        return [self.annotation_file(data_dir, split), self.boxes_file(data_dir)]

    def object_boxes(self, data_dir: Path) -> ObjectBoxes:
        """``BBoxes.json`` of ``data_dir``, read once per file version (validated whole)."""
        path = self.boxes_file(data_dir)
        try:
            stat = path.stat()
        except OSError:
            return load_object_boxes(path)  # raises the one-line "not found" naming the file
        key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
        if key not in self._boxes:
            self._boxes = {key: load_object_boxes(path)}
        return self._boxes[key]

    def load(self, data_dir: Path, split: str, connectivity: Any, allow_non_walk_gt: bool = False) -> list[dict]:
        return load_reverie_episodes(self.annotation_file(data_dir, split), connectivity, self.object_boxes(data_dir))

    def has_gt(self, item: Mapping) -> bool:
        return "obj_id" in item

    def score(self, env: Any, item: Mapping, record: Mapping) -> dict:
        pred = record.get("pred_obj_id")
        if pred is not None and not isinstance(pred, str):
            raise ValueError(f"'pred_obj_id' must be an object id string or null, got {pred!r:.40}")
        boxes = getattr(env, "object_boxes", None)
        if pred is not None and boxes is not None:
            last = record["trajectory"][-1][-1]
            if pred not in boxes.visible(item["scan"], last):
                raise ValueError(f"'pred_obj_id' {pred} is not an object visible from the stop viewpoint {last}")
        return {"metrics": episode_metrics(env.shortest_distances[item["scan"]], record["trajectory"], item["path"],
                                           item["goal_viewpoints"], pred, item["obj_id"])}

    def aggregate(self, records: Sequence[Mapping]) -> dict:
        return aggregate([r["metrics"] for r in records])

    def submission_entry(self, record: Mapping) -> dict:
        return submission_entry(record["instr_id"], record["submission"], record.get("pred_obj_id"))

    def validate_submission(self, entries: object, items: Sequence[dict], connectivity: Any,
                            require_all: bool = True) -> None:
        validate_submission_entries(entries, items, connectivity, require_all=require_all)


REVERIE_DATASET = register_dataset(Reverie())
