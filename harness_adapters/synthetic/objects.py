"""REVERIE-style object grounding in the synthetic world: landmark boxes and a REVERIE split.

``generate_reverie(out_dir, cfg)`` adds to a world written by :func:`world.generate_world`::

    out_dir/reverie/BBoxes.json                 {"{scan}_{vp}": {objId: {name, visible_pos, bbox2d}}}
    out_dir/reverie/REVERIE_{split}.json        one item per R2R path whose goal sees a landmark

in REVERIE's formats (``harness_adapters/datasets/reverie.py``), so the REVERIE harness, its
metrics and the grounding step run on images. A landmark's boxes come from the ray caster itself
(:func:`render.view_landmark_ids`): the box of its pixels in each of the 36 views, scaled from the
world's view size to REVERIE's 640 x 480; a view shows it when it covers at least
:data:`MIN_VISIBLE_PIXELS` pixels. As in REVERIE, a viewpoint also lists the landmarks of its room
that it does not see (with an empty ``visible_pos``). Object ids are the landmark's index in its house.

The target of a path is the landmark of the goal's room that the goal viewpoint sees largest (the
sum of its box areas there); paths whose goal sees no landmark of its room are left out. The
instructions are high-level like REVERIE's ("Go to the kitchen and find the red fridge").
"""
from __future__ import annotations

import json
import os
import random
from pathlib import Path

import numpy as np

from tagavlm_plugin.constants import NUM_VIEWS

from ..builtin.run_folder import write_json_atomic
from ..datasets.reverie import BBOXES_FILE, REVERIE_DIRNAME, REVERIE_FILE, VIEW_HEIGHT, VIEW_WIDTH
from .layout import House
from .render import build_scene, view_landmark_ids
from .world import SPLITS, WorldConfig, build_house

MIN_VISIBLE_PIXELS = 2
"""Pixels of a rendered view a landmark must cover to count as visible there."""
TEMPLATES = (
    "Go to the {room} and find the {landmark}.",
    "Find the {landmark} in the {room}.",
    "In the {room}, go to the {landmark}.",
    "Walk to the {room} and look for the {landmark}.",
    "The {landmark} in the {room}: go there.",
)
INSTRUCTIONS_PER_ITEM = 3


def viewpoint_boxes(house: House, ids: np.ndarray, room: int | None) -> dict[str, dict]:
    """REVERIE box entries of one viewpoint from its (36, H, W) landmark-id views."""
    height, width = ids.shape[1:]
    sx, sy = VIEW_WIDTH / width, VIEW_HEIGHT / height
    out: dict[str, dict] = {}
    for landmark in house.landmarks:
        views, boxes = [], []
        for view in range(NUM_VIEWS):
            ys, xs = np.nonzero(ids[view] == landmark.index)
            if len(xs) < MIN_VISIBLE_PIXELS:
                continue
            left, right = round(int(xs.min()) * sx), round((int(xs.max()) + 1) * sx)
            top, bottom = round(int(ys.min()) * sy), round((int(ys.max()) + 1) * sy)
            views.append(view)
            boxes.append([left, top, right - left, bottom - top])
        if views or landmark.room == room:
            out[str(landmark.index)] = {"name": landmark.name, "visible_pos": views, "bbox2d": boxes}
    return out


def house_boxes(house: House, cfg: WorldConfig) -> dict[str, dict]:
    """``BBoxes.json`` entries of every included viewpoint of ``house`` (rendered at ``cfg.render``'s view
    size). Excluded sweeps get none, as in the real file: DUET's REVERIE env ends the run (``exit(0)``)
    when a target is visible from a viewpoint off the navigation graph."""
    scene = build_scene(house)
    out = {}
    for vp in house.viewpoints:
        if not vp.included:
            continue
        room = house.room_at(vp.x, vp.y)
        ids = view_landmark_ids(scene, vp, cfg.render)
        out[f"{house.scan}_{vp.image_id}"] = viewpoint_boxes(house, ids, room.index if room else None)
    return out


def _target(house: House, boxes: dict[str, dict], goal: str) -> int | None:
    """The landmark of the goal's room the goal sees largest, or None."""
    vp = house.viewpoint(goal)
    room = house.room_at(vp.x, vp.y)
    if room is None:
        return None
    seen = boxes.get(f"{house.scan}_{goal}", {})
    best, best_area = None, 0.0
    for landmark in house.landmarks_in(room.index):
        entry = seen.get(str(landmark.index))
        area = sum(w * h for _, _, w, h in entry["bbox2d"]) if entry else 0.0
        if area > best_area:
            best, best_area = landmark.index, area
    return best


def reverie_items(house: House, boxes: dict[str, dict], r2r_items: list[dict], seed: int) -> list[dict]:
    """REVERIE items for the R2R paths of ``house`` (those whose goal sees a landmark of its room)."""
    items = []
    for item in r2r_items:
        obj = _target(house, boxes, item["path"][-1])
        if obj is None:
            continue
        landmark = house.landmarks[obj]
        room = house.rooms[landmark.room].kind
        rng = random.Random(f"{seed}:{item['path_id']}")
        texts = [t.format(room=room, landmark=landmark.name)
                 for t in rng.sample(TEMPLATES, INSTRUCTIONS_PER_ITEM)]
        items.append({"id": f"{item['path_id']}_{obj}", "path_id": item["path_id"], "objId": obj,
                      "scan": item["scan"], "path": item["path"], "heading": item["heading"],
                      "distance": item["distance"], "instructions": texts})
    return items


def generate_reverie(out_dir: str | os.PathLike, cfg: WorldConfig) -> dict[str, int]:
    """Write ``reverie/`` for the world ``cfg`` wrote in ``out_dir``; returns the items per split."""
    root = Path(out_dir)
    r2r = {split: json.loads((root / "r2r" / f"R2R_{split}.json").read_text(encoding="utf-8")) for split in SPLITS}
    boxes: dict[str, dict] = {}
    items: dict[str, list[dict]] = {split: [] for split in SPLITS}
    for index in range(cfg.seen_houses + cfg.unseen_houses):
        house, _ = build_house(cfg, index)
        found = house_boxes(house, cfg)
        boxes.update(found)
        for split in SPLITS:
            mine = [item for item in r2r[split] if item["scan"] == house.scan]
            items[split] += reverie_items(house, found, mine, cfg.seed)
    folder = root / REVERIE_DIRNAME
    folder.mkdir(parents=True, exist_ok=True)
    write_json_atomic(folder / BBOXES_FILE, boxes)
    for split in SPLITS:
        write_json_atomic(folder / REVERIE_FILE.format(split=split), items[split])
    return {split: len(items[split]) for split in SPLITS}
