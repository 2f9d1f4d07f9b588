"""R2R-style instructions from templates grounded in a path through a synthetic house.

A path is read as a sequence of rooms joined by doorways. Each instruction says how to leave the
start room, how to enter each following room (the door's colour, a turn, a landmark passed on the
way) and where to stop (the landmark nearest the goal, or the room). Every phrase has several
wordings, optional parts are dropped at random and the goal can be named before or after the route,
so the same path gets different sentences and an agent cannot pass by memorising strings: it must
match rooms, colours and objects to what it sees.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .layout import Door, House, Landmark, Viewpoint

TURN_THRESHOLD_RAD = math.radians(50.0)
"""A heading change larger than this at a doorway is described as a left/right turn."""
MAX_DISTINCT_TRIES = 20
"""Draws before giving up on making an extra instruction differ from the earlier ones."""

LEAVE = ("leave the {room}", "exit the {room}", "walk out of the {room}", "go out of the {room}",
         "head out of the {room}", "get out of the {room}")
CROSS = ("walk across the {room}", "go through the {room}", "cross the {room}", "move through the {room}")
ENTER = ("enter the {room}", "walk into the {room}", "head into the {room}", "continue into the {room}",
         "go into the {room}", "step into the {room}")
ENTER_DOOR = ("go through the {door} door into the {room}", "pass through the {door} doorway into the {room}",
              "take the {door} door to the {room}", "walk through the {door} door and into the {room}")
PASS = ("walk past the {landmark}", "pass the {landmark}", "go by the {landmark}", "walk by the {landmark}")
TURN = ("turn {side}", "make a {side}", "go {side}", "take a {side} turn")
STOP_AT = ("stop next to the {landmark}", "wait by the {landmark}", "stop near the {landmark}",
           "stand beside the {landmark}", "stop in front of the {landmark}", "wait next to the {landmark}")
STOP_IN = ("stop in the {room}", "wait in the {room}", "stop once you are in the {room}", "stop inside the {room}")
GOAL_FIRST = ("Your goal is the {landmark} in the {room}.", "Find the {landmark} in the {room}.",
              "Head for the {landmark} in the {room}.")
JOINERS = (", then ", ". Then ", " and ", ", ", ". ")
ENDINGS = ("", "", "", ". That is your goal")


@dataclass(frozen=True)
class RoomLeg:
    """One room of the path: the viewpoints walked in it and how it was entered."""

    room: int
    viewpoints: tuple[Viewpoint, ...]
    door: Door | None
    turn: str | None


def _heading(a: Viewpoint, b: Viewpoint) -> float:
    return math.atan2(b.x - a.x, b.y - a.y)


def _turn(before: float, after: float) -> str | None:
    delta = (after - before + math.pi) % (2 * math.pi) - math.pi  # clockwise positive
    if delta > TURN_THRESHOLD_RAD:
        return "right"
    if delta < -TURN_THRESHOLD_RAD:
        return "left"
    return None


def room_legs(house: House, path: Sequence[str]) -> list[RoomLeg]:
    """Split a path (viewpoint ids) into the rooms it crosses, with the door and turn at each entry."""
    vps = [house.viewpoint(v) for v in path]
    legs: list[RoomLeg] = []
    current: list[Viewpoint] = [vps[0]]
    door: Door | None = None
    turn: str | None = None
    for k in range(1, len(vps)):
        a, b = vps[k - 1], vps[k]
        if b.room == a.room:
            current.append(b)
            continue
        legs.append(RoomLeg(current[0].room, tuple(current), door, turn))
        door = next((d for d in house.doors if set(d.rooms) == {a.room, b.room}), None)
        turn = _turn(_heading(vps[k - 2], a), _heading(a, b)) if k >= 2 else None
        current = [b]
    legs.append(RoomLeg(current[0].room, tuple(current), door, turn))
    return legs


def _nearest_landmark(house: House, room: int, points: Sequence[Viewpoint]) -> Landmark | None:
    candidates = house.landmarks_in(room)
    if not candidates:
        return None
    return min(candidates, key=lambda lm: min(math.hypot(lm.x - p.x, lm.y - p.y) for p in points))


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _capitalise(sentence: str) -> str:
    parts = sentence.split(". ")
    return ". ".join(p[:1].upper() + p[1:] for p in parts)


def describe_path(house: House, path: Sequence[str], rng: np.random.Generator) -> str:
    """One instruction for ``path``; different ``rng`` states give different wordings."""
    if len(path) < 2:
        raise ValueError(f"a path to describe needs at least 2 viewpoints, got {len(path)}")
    legs = room_legs(house, path)
    room_name = {r.index: r.kind for r in house.rooms}
    goal_vp = house.viewpoint(path[-1])
    goal_room = room_name[legs[-1].room]
    goal_landmark = _nearest_landmark(house, legs[-1].room, [goal_vp])

    clauses: list[str] = []
    first = legs[0]
    start_landmark = _nearest_landmark(house, first.room, first.viewpoints[1:] or first.viewpoints)
    if len(legs) == 1:
        clauses.append(_pick(rng, CROSS).format(room=room_name[first.room]))
    else:
        if start_landmark is not None and len(first.viewpoints) > 1 and rng.random() < 0.5:
            clauses.append(_pick(rng, PASS).format(landmark=start_landmark.name))
        clauses.append(_pick(rng, LEAVE).format(room=room_name[first.room]))
    for n, leg in enumerate(legs[1:], start=1):
        if leg.turn is not None and rng.random() < 0.7:
            clauses.append(_pick(rng, TURN).format(side=leg.turn))
        if leg.door is not None and rng.random() < 0.6:
            clauses.append(_pick(rng, ENTER_DOOR).format(door=leg.door.colour, room=room_name[leg.room]))
        else:
            clauses.append(_pick(rng, ENTER).format(room=room_name[leg.room]))
        is_last = n == len(legs) - 1
        passed = _nearest_landmark(house, leg.room, leg.viewpoints)
        if not is_last and passed is not None and rng.random() < 0.6:
            clauses.append(_pick(rng, PASS).format(landmark=passed.name))

    goal_first = goal_landmark is not None and rng.random() < 0.2
    if goal_landmark is not None and (goal_first or rng.random() < 0.8):
        stop = _pick(rng, STOP_AT).format(landmark=goal_landmark.name)
        if rng.random() < 0.3:
            stop += f" in the {goal_room}"
    else:
        stop = _pick(rng, STOP_IN).format(room=goal_room)
    clauses.append(stop + _pick(rng, ENDINGS))

    text = clauses[0]
    for clause in clauses[1:]:
        text += _pick(rng, JOINERS) + clause
    text = _capitalise(text) + "."
    if goal_first:
        text = GOAL_FIRST[int(rng.integers(len(GOAL_FIRST)))].format(
            landmark=goal_landmark.name, room=goal_room) + " " + text  # type: ignore[union-attr]
    return text


def path_instructions(house: House, path: Sequence[str], rng: np.random.Generator, count: int) -> list[str]:
    """``count`` instructions for one path, distinct where the templates allow it (R2R has 3)."""
    out: list[str] = []
    for _ in range(count):
        text = describe_path(house, path, rng)
        for _try in range(MAX_DISTINCT_TRIES):
            if text not in out:
                break
            text = describe_path(house, path, rng)
        out.append(text)
    return out
