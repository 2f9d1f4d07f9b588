"""Procedural floor plans: rooms on a grid, doors between them, landmarks and viewpoints.

A house is a connected set of cells of a small grid (so houses have irregular outlines and rooms
with a single door, i.e. dead ends); every cell is one rectangular room of a distinct type. Doors
follow a random spanning tree of the adjacent rooms plus a few extra doors (loops). Viewpoints sit
on a jittered grid inside each room, about ``VIEWPOINT_SPACING_M`` apart like Matterport sweeps,
and the navigation edges are: neighbouring viewpoints of the same room (the four grid neighbours,
plus the diagonal ones when asked for), and one edge through each door between the viewpoints
nearest to it on either side. Everything is drawn from one
``numpy.random.Generator`` so a house is a pure function of its seed.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

CAMERA_HEIGHT_M = 1.5
"""Camera height above the floor (Matterport's ``height``); connectivity z = floor + this."""
WALL_HEIGHT_M = 2.6
"""Floor-to-ceiling height."""
DOOR_HEIGHT_M = 2.05
"""Height of a doorway opening; the wall above it (the lintel) is painted in the door's colour."""
DOOR_WIDTH_M = 1.0
"""Width of a doorway opening."""
DOOR_MARGIN_M = 0.7
"""Minimum distance from a doorway's centre to the corner of its wall."""
WALL_INSET_M = 0.05
"""Each room draws its walls this far inside its rectangle, so a shared wall shows each room's
own colour from its own side."""
VIEWPOINT_SPACING_M = 2.2
"""Target spacing of the viewpoint grid inside a room (Matterport sweeps are ~2 m apart)."""
VIEWPOINT_JITTER_M = 0.3
"""Uniform jitter of viewpoint positions; it also breaks ties between equal-length paths."""
VIEWPOINT_WALL_MARGIN_M = 1.0
"""Viewpoints keep at least this distance from the walls (closer, a view shows nothing but wall)."""
MAX_VIEWPOINTS_PER_AXIS = 3
"""Cap of the per-room viewpoint grid along x and y."""
DIAGONAL_EDGE_MAX_M = 3.6
"""With ``diagonal_edges``, diagonal neighbours of a room's viewpoint grid are connected when closer
than this."""
LANDMARK_WALL_GAP_M = 0.25
"""Free space between a landmark and the wall it stands against."""
LANDMARK_CLEARANCE_M = 0.6
"""Minimum free distance between a landmark and any viewpoint (so no camera is inside an object)."""
DOOR_CLEARANCE_M = 1.3
"""Landmarks keep this distance from door centres so doorways stay visible and passable."""
EXCLUDED_SPACING_M = 0.9
"""Minimum distance from an excluded sweep to any other viewpoint."""
PLACEMENT_TRIES = 200
"""Attempts to place one landmark or excluded viewpoint before giving up on it."""

ROOM_STYLES: dict[str, tuple[tuple[int, int, int], tuple[int, int, int]]] = {
    # room type: (wall RGB, floor RGB); muted so saturated landmark colours stand out
    "kitchen": ((222, 214, 170), (150, 150, 146)),
    "bedroom": ((176, 196, 222), (139, 110, 80)),
    "bathroom": ((196, 228, 226), (214, 214, 206)),
    "living room": ((214, 190, 160), (112, 82, 60)),
    "hallway": ((206, 204, 192), (168, 140, 104)),
    "office": ((188, 200, 178), (98, 100, 118)),
    "dining room": ((222, 184, 172), (134, 98, 72)),
    "laundry room": ((206, 208, 230), (180, 178, 168)),
    "family room": ((200, 178, 196), (120, 110, 96)),
}
"""Room types of a house (each at most once per house) and their wall/floor colours."""

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (216, 32, 32),
    "blue": (32, 64, 216),
    "green": (30, 160, 60),
    "yellow": (236, 204, 20),
    "orange": (242, 128, 20),
    "purple": (136, 48, 176),
    "black": (24, 24, 24),
    "pink": (236, 96, 168),
}
"""Landmark and door colours: saturated, far from every wall and floor colour."""


@dataclass(frozen=True)
class ObjectKind:
    """A landmark type: footprint radius, vertical extent above the floor, the rooms it occurs in."""

    name: str
    radius: float
    z_low: float
    z_high: float
    rooms: tuple[str, ...]


_ANY = tuple(ROOM_STYLES)
OBJECT_KINDS: tuple[ObjectKind, ...] = (
    ObjectKind("sofa", 0.55, 0.0, 0.9, ("living room", "family room", "office")),
    ObjectKind("armchair", 0.4, 0.0, 1.0, ("living room", "family room", "bedroom", "office")),
    ObjectKind("television", 0.35, 0.5, 1.3, ("living room", "family room", "bedroom")),
    ObjectKind("plant", 0.3, 0.0, 1.4, _ANY),
    ObjectKind("lamp", 0.22, 0.0, 1.8, ("living room", "bedroom", "office", "family room", "hallway")),
    ObjectKind("painting", 0.3, 1.2, 1.9, _ANY),
    ObjectKind("bed", 0.6, 0.0, 0.65, ("bedroom",)),
    ObjectKind("wardrobe", 0.45, 0.0, 2.1, ("bedroom", "hallway")),
    ObjectKind("fridge", 0.4, 0.0, 1.9, ("kitchen",)),
    ObjectKind("stove", 0.35, 0.0, 0.95, ("kitchen",)),
    ObjectKind("table", 0.5, 0.0, 0.8, ("kitchen", "dining room", "family room")),
    ObjectKind("bookshelf", 0.45, 0.0, 2.0, ("office", "living room", "family room")),
    ObjectKind("desk", 0.45, 0.0, 0.8, ("office", "bedroom")),
    ObjectKind("bathtub", 0.55, 0.0, 0.6, ("bathroom",)),
    ObjectKind("sink", 0.3, 0.0, 0.95, ("bathroom", "kitchen", "laundry room")),
    ObjectKind("mirror", 0.3, 1.0, 1.9, ("bathroom", "hallway", "bedroom")),
    ObjectKind("washing machine", 0.35, 0.0, 0.9, ("laundry room",)),
    ObjectKind("chandelier", 0.35, 1.9, 2.45, ("dining room", "living room", "hallway")),
    ObjectKind("coat rack", 0.2, 0.0, 1.8, ("hallway",)),
    ObjectKind("bench", 0.4, 0.0, 0.5, ("hallway", "laundry room")),
)
"""Landmark types; every room type has several."""


@dataclass(frozen=True)
class Room:
    """An axis-aligned rectangular room ``[x0, x1] × [y0, y1]`` (metres) in grid cell ``cell``."""

    index: int
    kind: str
    cell: tuple[int, int]
    x0: float
    y0: float
    x1: float
    y1: float

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1

    @property
    def center(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)


@dataclass(frozen=True)
class Door:
    """A doorway between rooms ``rooms`` on the wall ``axis == const`` at ``(cx, cy)``.

    ``axis`` is ``"x"`` for a wall at constant x (the opening spans y) and ``"y"`` otherwise.
    """

    index: int
    rooms: tuple[int, int]
    axis: str
    cx: float
    cy: float
    colour: str


@dataclass(frozen=True)
class Landmark:
    """A coloured object: a vertical cylinder of ``radius`` between ``z_low`` and ``z_high``."""

    index: int
    room: int
    colour: str
    kind: str
    x: float
    y: float
    radius: float
    z_low: float
    z_high: float

    @property
    def name(self) -> str:
        return f"{self.colour} {self.kind}"


@dataclass(frozen=True)
class Viewpoint:
    """A panorama sweep location; ``included=False`` ones exist in the file but are not navigable."""

    index: int
    image_id: str
    room: int
    x: float
    y: float
    included: bool = True


@dataclass
class House:
    """One scan: rooms, doors, landmarks, viewpoints and the navigation edges (viewpoint indices)."""

    scan: str
    rooms: list[Room]
    doors: list[Door]
    landmarks: list[Landmark]
    viewpoints: list[Viewpoint]
    edges: set[tuple[int, int]] = field(default_factory=set)

    def room_at(self, x: float, y: float) -> Room | None:
        for room in self.rooms:
            if room.contains(x, y):
                return room
        return None

    def viewpoint(self, image_id: str) -> Viewpoint:
        for vp in self.viewpoints:
            if vp.image_id == image_id:
                return vp
        raise KeyError(f"viewpoint {image_id!r} is not in house {self.scan}")

    def nav_graph(self) -> nx.Graph:
        """The navigation graph with DUET's rule (both ends included), weights in metres."""
        graph = nx.Graph()
        for vp in self.viewpoints:
            if vp.included:
                graph.add_node(vp.image_id, position=(vp.x, vp.y, CAMERA_HEIGHT_M))
        for i, j in sorted(self.edges):  # sorted: adjacency order must not depend on set internals
            a, b = self.viewpoints[i], self.viewpoints[j]
            if a.included and b.included:
                graph.add_edge(a.image_id, b.image_id, weight=math.hypot(a.x - b.x, a.y - b.y))
        return graph

    def doors_of_room(self, room: int) -> list[Door]:
        return [d for d in self.doors if room in d.rooms]

    def landmarks_in(self, room: int) -> list[Landmark]:
        return [lm for lm in self.landmarks if lm.room == room]


def viewpoint_id(scan: str, index: int, salt: int) -> str:
    """A 32-hex-digit id like Matterport's, stable for (scan, index, salt)."""
    return hashlib.md5(f"{salt}:{scan}:{index}".encode()).hexdigest()


def _grow_cells(rng: np.random.Generator, rows: int, cols: int, n_rooms: int) -> list[tuple[int, int]]:
    """A random connected set of ``n_rooms`` grid cells (grown from a random seed cell)."""
    start = (int(rng.integers(rows)), int(rng.integers(cols)))
    cells = [start]
    while len(cells) < n_rooms:
        frontier = sorted({
            (r + dr, c + dc)
            for r, c in cells
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= r + dr < rows and 0 <= c + dc < cols and (r + dr, c + dc) not in cells
        })
        cells.append(frontier[int(rng.integers(len(frontier)))])
    return cells


def _shared_wall(a: Room, b: Room) -> tuple[str, float, float, float] | None:
    """(axis, wall coordinate, lo, hi) of the wall shared by grid-adjacent rooms, else None."""
    (ra, ca), (rb, cb) = a.cell, b.cell
    if ra == rb and abs(ca - cb) == 1:
        x = a.x1 if ca < cb else a.x0
        return "x", x, max(a.y0, b.y0), min(a.y1, b.y1)
    if ca == cb and abs(ra - rb) == 1:
        y = a.y1 if ra < rb else a.y0
        return "y", y, max(a.x0, b.x0), min(a.x1, b.x1)
    return None


def _place_doors(rng: np.random.Generator, rooms: list[Room], extra_door_prob: float) -> list[Door]:
    """A random spanning tree of adjacent rooms (every room reachable) plus some loop doors."""
    pairs = [(i, j) for i in range(len(rooms)) for j in range(i + 1, len(rooms)) if _shared_wall(rooms[i], rooms[j])]
    order = rng.permutation(len(pairs))
    parent = list(range(len(rooms)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen = []
    for k in order:
        i, j = pairs[int(k)]
        if find(i) != find(j):
            parent[find(i)] = find(j)
            chosen.append((i, j))
        elif rng.random() < extra_door_prob:
            chosen.append((i, j))
    colour_names = list(COLOURS)
    colour_order = rng.permutation(len(colour_names))
    doors = []
    for n, (i, j) in enumerate(sorted(chosen)):
        axis, coord, lo, hi = _shared_wall(rooms[i], rooms[j])  # type: ignore[misc]
        along = float(rng.uniform(lo + DOOR_MARGIN_M, hi - DOOR_MARGIN_M))
        cx, cy = (coord, along) if axis == "x" else (along, coord)
        colour = colour_names[int(colour_order[n % len(colour_names)])]
        doors.append(Door(index=n, rooms=(i, j), axis=axis, cx=cx, cy=cy, colour=colour))
    return doors


def _room_viewpoints(rng: np.random.Generator, room: Room) -> list[tuple[int, int, float, float]]:
    """(grid i, grid j, x, y) of a jittered viewpoint grid inside ``room``."""
    w, d = room.x1 - room.x0, room.y1 - room.y0
    nx_ = int(np.clip(round(w / VIEWPOINT_SPACING_M), 1, MAX_VIEWPOINTS_PER_AXIS))
    ny_ = int(np.clip(round(d / VIEWPOINT_SPACING_M), 1, MAX_VIEWPOINTS_PER_AXIS))
    out = []
    for i in range(nx_):
        for j in range(ny_):
            x = room.x0 + (i + 0.5) * w / nx_ + rng.uniform(-VIEWPOINT_JITTER_M, VIEWPOINT_JITTER_M)
            y = room.y0 + (j + 0.5) * d / ny_ + rng.uniform(-VIEWPOINT_JITTER_M, VIEWPOINT_JITTER_M)
            x = float(np.clip(x, room.x0 + VIEWPOINT_WALL_MARGIN_M, room.x1 - VIEWPOINT_WALL_MARGIN_M))
            y = float(np.clip(y, room.y0 + VIEWPOINT_WALL_MARGIN_M, room.y1 - VIEWPOINT_WALL_MARGIN_M))
            out.append((i, j, round(x, 4), round(y, 4)))
    return out


def _place_landmarks(rng: np.random.Generator, rooms: list[Room], doors: list[Door],
                     points: list[tuple[float, float]], per_room: tuple[int, int]) -> list[Landmark]:
    """1..n landmarks per room against its walls, away from viewpoints, doors and each other;
    (colour, kind) is unique in the house so an instruction's landmark names one object."""
    used_names: set[str] = set()
    landmarks: list[Landmark] = []
    colour_names = list(COLOURS)
    for room in rooms:
        kinds = [k for k in OBJECT_KINDS if room.kind in k.rooms]
        count = int(rng.integers(per_room[0], per_room[1] + 1))
        for _ in range(count):
            for _try in range(PLACEMENT_TRIES):
                kind = kinds[int(rng.integers(len(kinds)))]
                colour = colour_names[int(rng.integers(len(colour_names)))]
                if f"{colour} {kind.name}" in used_names:
                    continue
                gap = kind.radius + LANDMARK_WALL_GAP_M + WALL_INSET_M
                side = int(rng.integers(4))
                if side < 2:  # against a wall of constant x
                    x = room.x0 + gap if side == 0 else room.x1 - gap
                    y = float(rng.uniform(room.y0 + gap, room.y1 - gap))
                else:
                    y = room.y0 + gap if side == 2 else room.y1 - gap
                    x = float(rng.uniform(room.x0 + gap, room.x1 - gap))
                if any(math.hypot(x - px, y - py) < kind.radius + LANDMARK_CLEARANCE_M for px, py in points):
                    continue
                if any(math.hypot(x - d.cx, y - d.cy) < DOOR_CLEARANCE_M for d in doors):
                    continue
                if any(math.hypot(x - o.x, y - o.y) < kind.radius + o.radius + LANDMARK_WALL_GAP_M for o in landmarks):
                    continue
                used_names.add(f"{colour} {kind.name}")
                landmarks.append(Landmark(len(landmarks), room.index, colour, kind.name, round(x, 4), round(y, 4),
                                          kind.radius, kind.z_low, kind.z_high))
                break
    return landmarks


def generate_house(rng: np.random.Generator, scan: str, *, n_rooms: int, grid: tuple[int, int],
                   room_size_m: tuple[float, float], landmarks_per_room: tuple[int, int],
                   extra_door_prob: float, excluded_viewpoints: int, id_salt: int,
                   diagonal_edges: bool = False) -> House:
    """One procedural house (see the module docstring); its navigation graph is connected.

    ``diagonal_edges`` also links diagonal neighbours of a room's viewpoint grid. Without them the
    candidates of a node inside a room lie ~90 degrees apart, so a doorway shows in the view towards
    one of them (views are ~75 degrees wide); with them, neighbours 45 degrees apart often share it.
    """
    rows, cols = grid
    if not 1 <= n_rooms <= min(rows * cols, len(ROOM_STYLES)):
        raise ValueError(f"n_rooms={n_rooms} must be in [1, {min(rows * cols, len(ROOM_STYLES))}] for grid {grid}")
    widths = rng.uniform(*room_size_m, size=cols)
    depths = rng.uniform(*room_size_m, size=rows)
    xs = np.concatenate([[0.0], np.cumsum(widths)]).round(4)
    ys = np.concatenate([[0.0], np.cumsum(depths)]).round(4)
    cells = _grow_cells(rng, rows, cols, n_rooms)
    kinds = list(ROOM_STYLES)
    kind_order = rng.permutation(len(kinds))
    rooms = [
        Room(index=n, kind=kinds[int(kind_order[n])], cell=(r, c),
             x0=float(xs[c]), y0=float(ys[r]), x1=float(xs[c + 1]), y1=float(ys[r + 1]))
        for n, (r, c) in enumerate(cells)
    ]
    doors = _place_doors(rng, rooms, extra_door_prob)

    viewpoints: list[Viewpoint] = []
    edges: set[tuple[int, int]] = set()
    for room in rooms:
        grid_points = _room_viewpoints(rng, room)
        by_cell = {}
        for gi, gj, x, y in grid_points:
            index = len(viewpoints)
            by_cell[(gi, gj)] = index
            viewpoints.append(Viewpoint(index, viewpoint_id(scan, index, id_salt), room.index, x, y))
        for (gi, gj), a in by_cell.items():
            for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)) if diagonal_edges else ((1, 0), (0, 1)):
                b = by_cell.get((gi + di, gj + dj))
                if b is None:
                    continue
                pa, pb = viewpoints[a], viewpoints[b]
                if di and dj and math.hypot(pa.x - pb.x, pa.y - pb.y) > DIAGONAL_EDGE_MAX_M:
                    continue
                edges.add((min(a, b), max(a, b)))
    for door in doors:
        ends = []
        for r in door.rooms:
            in_room = [vp for vp in viewpoints if vp.room == r]
            ends.append(min(in_room, key=lambda vp: math.hypot(vp.x - door.cx, vp.y - door.cy)).index)
        edges.add((min(ends), max(ends)))

    points = [(vp.x, vp.y) for vp in viewpoints]
    # Excluded sweeps (MatterSim's included=false) share edges with their room, so a harness that
    # forgets the "j.included" half of the edge rule would walk into them.
    for _ in range(excluded_viewpoints):
        for _try in range(PLACEMENT_TRIES):
            room = rooms[int(rng.integers(len(rooms)))]
            x = round(float(rng.uniform(room.x0 + VIEWPOINT_WALL_MARGIN_M, room.x1 - VIEWPOINT_WALL_MARGIN_M)), 4)
            y = round(float(rng.uniform(room.y0 + VIEWPOINT_WALL_MARGIN_M, room.y1 - VIEWPOINT_WALL_MARGIN_M)), 4)
            if all(math.hypot(x - px, y - py) > EXCLUDED_SPACING_M for px, py in points):
                index = len(viewpoints)
                viewpoints.append(
                    Viewpoint(index, viewpoint_id(scan, index, id_salt), room.index, x, y, included=False)
                )
                for vp in viewpoints[:-1]:
                    if vp.room == room.index and vp.included:
                        edges.add((vp.index, index))
                points.append((x, y))
                break
        else:
            raise RuntimeError(f"house {scan}: no room has space for an excluded viewpoint; lower excluded_viewpoints")

    landmarks = _place_landmarks(rng, rooms, doors, points, landmarks_per_room)
    house = House(scan=scan, rooms=rooms, doors=doors, landmarks=landmarks, viewpoints=viewpoints, edges=edges)
    graph = house.nav_graph()
    if not nx.is_connected(graph):  # by construction it is; guard the invariant loudly
        raise RuntimeError(f"house {scan}: navigation graph is not connected")
    return house
