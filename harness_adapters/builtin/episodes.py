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

from tagavlm_plugin.agent_api import Episode
from tagavlm_plugin.constants import VIEW_STEP_RAD, VIEWS_PER_ROW

from .connectivity import Connectivity, read_json_list

R2R_DIRNAME = "r2r"
R2R_FILE = "R2R_{split}.json"
R2R_ENC_FILE = "R2R_{split}_enc.json"
REQUIRED_ITEM_KEYS = ("scan", "path_id", "path", "heading", "instructions")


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


def available_splits(data_dir: str | Path) -> list[str]:
    """Splits with an annotation file under ``{data_dir}/r2r`` (``R2R_{split}.json`` or ``_enc``)."""
    folder = r2r_dir(data_dir)
    if not folder.is_dir():
        return []
    names = set()
    for path in folder.glob("R2R_*.json"):
        stem = path.name[len("R2R_"):-len(".json")]
        names.add(stem[:-len("_enc")] if stem.endswith("_enc") else stem)
    return sorted(names)


def split_file(data_dir: str | Path, split: str) -> Path:
    """The annotation file of ``split``, preferring DUET's ``_enc`` variant when both exist."""
    folder = r2r_dir(data_dir)
    for pattern in (R2R_ENC_FILE, R2R_FILE):
        path = folder / pattern.format(split=split)
        if path.is_file():
            return path
    known = available_splits(data_dir)
    raise ValueError(
        f"unknown split {split!r}: no {folder / R2R_FILE.format(split=split)}"
        + (f" (available: {', '.join(known)})" if known else f" and no R2R files in {folder}")
    )


def load_episodes_file(path: str | Path, connectivity: Connectivity | None = None) -> list[dict]:
    """DUET-style episode dicts of one R2R-format annotation file, one per instruction, in file order.

    The file may live anywhere (an R2R split, an augmentation file such as ScaleVLN/HM3D with its
    own connectivity); :func:`load_episodes` is this on ``split_file(data_dir, split)``. Every
    item must have ``scan``, ``path_id``, a non-empty ``path``, a finite ``heading`` and
    ``instructions``; a bad one raises ValueError naming the file and the item (``item #n`` or
    its ``path_id``). With ``connectivity`` the scans and path viewpoints are then checked as in
    :func:`check_episodes`.
    """
    path = Path(path)
    items = read_json_list(path, "paths")
    episodes: list[dict] = []
    for n, item in enumerate(items):
        if not isinstance(item, dict):
            raise ValueError(f"{path}: item #{n} is a {type(item).__name__}, expected an object")
        missing = [k for k in REQUIRED_ITEM_KEYS if k not in item]
        if missing:
            raise ValueError(f"{path}: item #{n} has no {missing[0]!r}")
        where = f"{path}: path_id {item['path_id']}"
        if not item["path"]:
            raise ValueError(f"{where}: empty 'path'")
        if not isinstance(item["heading"], (int, float)) or not math.isfinite(item["heading"]):
            raise ValueError(f"{where}: 'heading' must be a finite number, got {item['heading']!r}")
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
    if connectivity is not None:
        check_episodes(episodes, connectivity, path)
    return episodes


def check_episodes(episodes: list[dict], connectivity: Connectivity, source: str | Path) -> None:
    """Raise ValueError when an episode's scan or a path viewpoint is not in ``connectivity``.

    A separate step so that a caller can first read a file (:func:`load_episodes_file` without
    connectivity), build a :class:`Connectivity` restricted to the scans it names (an
    augmentation connectivity folder need not have ``scans.txt``), then check. The error names
    ``source`` (the annotation file), the ``path_id`` and the bad value.
    """
    for episode in episodes:
        where = f"{source}: path_id {episode['path_id']}"
        try:
            graph = connectivity.graph(episode["scan"])
        except (ValueError, FileNotFoundError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        for vp in episode["path"]:
            if vp not in graph:
                raise ValueError(f"{where}: viewpoint {vp!r} is not an included viewpoint of scan {episode['scan']}")


def load_episodes(data_dir: str | Path, split: str, connectivity: Connectivity | None = None) -> list[dict]:
    """DUET-style episode dicts of ``split``, one per instruction, in file order.

    Reads :func:`split_file` with :func:`load_episodes_file`; with ``connectivity`` every scan and
    path viewpoint is checked, and an unknown one raises ValueError naming the file, the
    ``path_id`` and the value.
    """
    return load_episodes_file(split_file(data_dir, split), connectivity)


def to_agent_episode(item: dict) -> Episode:
    """What an agent may know at the start: no path, no goal; the heading as snapped by the sim."""
    heading, _ = snap_heading(item["heading"])
    return Episode(instr_id=item["instr_id"], scan=item["scan"], start_viewpoint=item["path"][0],
                   heading=heading, instruction=item["instruction"])
