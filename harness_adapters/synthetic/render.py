"""A small column ray caster: the 36 discrete views and the skybox of a viewpoint (numpy only).

Each image column is one horizontal ray from the camera over the floor plan; it is intersected with
every wall segment (walls are split around doorways; the part above a doorway is a lintel in the
door's colour, and the jambs are painted the same colour so a door is recognisable from afar) and
with every landmark cylinder. For each pixel row the height of the ray at a hit's distance decides
whether that surface covers the pixel; the nearest covering surface wins, otherwise the pixel is
floor (the floor colour of the room under that point) or ceiling. Perspective therefore makes
nearer things larger and lets a view look through a doorway into the next room.

View geometry follows MatterSim (DESIGN.md §3): view ``12·row + col`` looks at heading
``col·30°`` (clockwise from +y) and elevation ``(row − 1)·30°``, with a 60° vertical field of view.
Columns use the exact pinhole heading; rows use the elevation plus the pixel's vertical angle, which
ignores the small pitch/heading coupling of a tilted pinhole — plenty for a synthetic world.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tagavlm_plugin.constants import HORIZON_ROW, NUM_VIEWS, VIEW_STEP_RAD, VIEWS_PER_ROW

from .layout import (
    CAMERA_HEIGHT_M,
    COLOURS,
    DOOR_HEIGHT_M,
    DOOR_WIDTH_M,
    ROOM_STYLES,
    WALL_HEIGHT_M,
    WALL_INSET_M,
    House,
    Viewpoint,
)

VIEW_ROWS = NUM_VIEWS // VIEWS_PER_ROW
"""Elevation rows of the discrete views (down, horizon, up)."""
DOOR_JAMB_M = 0.12
"""Width of the coloured jamb painted on each side of a doorway."""
CEILING_RGB = (236, 234, 228)
"""Ceiling colour (all rooms)."""
GAP_FLOOR_RGB = (90, 84, 76)
"""Floor colour under the thin gap between two rooms' walls."""
FLOOR_TILE_M = 1.0
"""Floor checker size; the pattern gives a depth cue on the otherwise flat floor."""
FLOOR_TILE_CONTRAST = 0.08
"""Relative brightness difference of the floor checker."""
SHADE_PER_M = 0.06
"""Walls, floor and ceiling darken by this fraction per metre (a depth cue)."""
MIN_SHADE = 0.5
"""Darkest shading factor."""
Y_WALL_SHADE = 0.85
"""Walls of constant y are drawn darker than walls of constant x so corners show."""
BASEBOARD_M = 0.12
"""Walls get a darker skirting board up to this height: a horizontal cue for height and distance."""
BASEBOARD_SHADE = 0.6
"""Brightness factor of the skirting board."""
FLOOR_RASTER_M = 0.05
"""Cell size of the raster that maps a floor point to its room (cheaper than testing rectangles)."""
SKYBOX_SIDES = 4
"""Side faces of the skybox (90° each)."""
SKYBOX_SIDE_STEP_RAD = 2 * math.pi / SKYBOX_SIDES
"""Heading between the centres of neighbouring side faces."""
EPS = 1e-9


@dataclass(frozen=True)
class RenderConfig:
    """Image sizes and optics of the synthetic camera."""

    view_width: int = 64
    """Width of a discrete view in pixels."""
    view_height: int = 48
    """Height of a discrete view (4:3 like MatterSim's 640×480)."""
    vfov_deg: float = 60.0
    """Vertical field of view of a discrete view (DUET/MapGPT use 60°)."""
    skybox_face: int = 64
    """Side of one square cube face of the skybox panorama (the file is 6 faces wide)."""

    def __post_init__(self) -> None:
        for name in ("view_width", "view_height", "skybox_face"):
            if getattr(self, name) < 4:
                raise ValueError(f"{name} must be >= 4 pixels, got {getattr(self, name)}")
        if not 1.0 <= self.vfov_deg < 170.0:
            raise ValueError(f"vfov_deg must be in [1, 170) degrees, got {self.vfov_deg}")


@dataclass
class _Scene:
    """A house as flat arrays: wall segments and landmark cylinders, plus floor rectangles."""

    seg_p: np.ndarray  # (S, 2) segment start
    seg_q: np.ndarray  # (S, 2) segment end
    seg_z: np.ndarray  # (S, 2) covered height range [low, high]
    seg_rgb: np.ndarray  # (S, 3) float colour (orientation shade applied)
    seg_full: np.ndarray  # (S,) bool: floor-to-ceiling (occludes everything behind it)
    cyl_c: np.ndarray  # (L, 2) centres
    cyl_r: np.ndarray  # (L,) radii
    cyl_z: np.ndarray  # (L, 2)
    cyl_rgb: np.ndarray  # (L, 3)
    floor_origin: np.ndarray  # (2,) world x, y of raster cell (0, 0)
    floor_raster: np.ndarray  # (GX, GY) index into floor_rgb of the floor under each cell
    floor_rgb: np.ndarray  # (R + 1, 3) room floor colours, last row = the gap between rooms


def _wall_pieces(lo: float, hi: float, openings: list[float]) -> list[tuple[float, float, str]]:
    """Split wall ``[lo, hi]`` around door centres: (a, b, kind) with kind wall / jamb / lintel."""
    pieces = []
    cursor = lo
    half = DOOR_WIDTH_M / 2
    for centre in sorted(openings):
        a, b = centre - half, centre + half
        pieces.append((cursor, a - DOOR_JAMB_M, "wall"))
        pieces.append((a - DOOR_JAMB_M, a, "jamb"))
        pieces.append((a, b, "lintel"))
        pieces.append((b, b + DOOR_JAMB_M, "jamb"))
        cursor = b + DOOR_JAMB_M
    pieces.append((cursor, hi, "wall"))
    return [(a, b, kind) for a, b, kind in pieces if b - a > EPS]


def build_scene(house: House) -> _Scene:
    """Turn a house into the flat arrays the ray caster intersects."""
    seg_p, seg_q, seg_z, seg_rgb, seg_full = [], [], [], [], []
    for room in house.rooms:
        wall_rgb = np.asarray(ROOM_STYLES[room.kind][0], float)
        x0, y0 = room.x0 + WALL_INSET_M, room.y0 + WALL_INSET_M
        x1, y1 = room.x1 - WALL_INSET_M, room.y1 - WALL_INSET_M
        # (axis, wall coordinate in the room, the rectangle edge doors sit on, span)
        sides = (("x", x0, room.x0, y0, y1), ("x", x1, room.x1, y0, y1),
                 ("y", y0, room.y0, x0, x1), ("y", y1, room.y1, x0, x1))
        for axis, coord, edge, lo, hi in sides:
            doors = [d for d in house.doors_of_room(room.index)
                     if d.axis == axis and abs((d.cx if axis == "x" else d.cy) - edge) < 1e-6]
            door_at = {(d.cy if axis == "x" else d.cx): d for d in doors}
            for a, b, kind in _wall_pieces(lo, hi, list(door_at)):
                if kind == "wall":
                    rgb, z = wall_rgb, (0.0, WALL_HEIGHT_M)
                else:
                    door = min(doors, key=lambda d: abs((d.cy if axis == "x" else d.cx) - (a + b) / 2))
                    rgb = np.asarray(COLOURS[door.colour], float)
                    z = (DOOR_HEIGHT_M, WALL_HEIGHT_M) if kind == "lintel" else (0.0, WALL_HEIGHT_M)
                p, q = ((coord, a), (coord, b)) if axis == "x" else ((a, coord), (b, coord))
                seg_p.append(p)
                seg_q.append(q)
                seg_z.append(z)
                seg_rgb.append(rgb * (Y_WALL_SHADE if axis == "y" else 1.0))
                seg_full.append(kind != "lintel")
    lms = house.landmarks
    # floor raster: each cell holds the index of the room whose rectangle contains its centre
    x_min = min(r.x0 for r in house.rooms) - FLOOR_RASTER_M
    y_min = min(r.y0 for r in house.rooms) - FLOOR_RASTER_M
    gx = int(math.ceil((max(r.x1 for r in house.rooms) - x_min) / FLOOR_RASTER_M)) + 2
    gy = int(math.ceil((max(r.y1 for r in house.rooms) - y_min) / FLOOR_RASTER_M)) + 2
    cx = x_min + (np.arange(gx) + 0.5) * FLOOR_RASTER_M  # (GX,)
    cy = y_min + (np.arange(gy) + 0.5) * FLOOR_RASTER_M  # (GY,)
    raster = np.full((gx, gy), len(house.rooms), np.intp)  # default: gap colour
    for room in house.rooms:
        in_x = (cx >= room.x0) & (cx <= room.x1)
        in_y = (cy >= room.y0) & (cy <= room.y1)
        raster[np.ix_(in_x, in_y)] = room.index
    floor_rgb = [ROOM_STYLES[r.kind][1] for r in house.rooms] + [GAP_FLOOR_RGB]
    return _Scene(
        seg_p=np.asarray(seg_p, float).reshape(-1, 2),
        seg_q=np.asarray(seg_q, float).reshape(-1, 2),
        seg_z=np.asarray(seg_z, float).reshape(-1, 2),
        seg_rgb=np.asarray(seg_rgb, float).reshape(-1, 3),
        seg_full=np.asarray(seg_full, bool),
        cyl_c=np.asarray([(lm.x, lm.y) for lm in lms], float).reshape(-1, 2),
        cyl_r=np.asarray([lm.radius for lm in lms], float),
        cyl_z=np.asarray([(lm.z_low, lm.z_high) for lm in lms], float).reshape(-1, 2),
        cyl_rgb=np.asarray([COLOURS[lm.colour] for lm in lms], float).reshape(-1, 3),
        floor_origin=np.asarray([x_min, y_min], float),
        floor_raster=raster,
        floor_rgb=np.asarray(floor_rgb, float),
    )


def _shade(distance: np.ndarray) -> np.ndarray:
    return np.clip(1.0 - SHADE_PER_M * distance, MIN_SHADE, 1.0)


@dataclass
class _Hits:
    """The nearest surface covering each pixel of a batch of columns (see :func:`_surface_hits`)."""

    hit_any: np.ndarray  # (C, P) bool: a wall or landmark covers the pixel
    hit_surface: np.ndarray  # (C, P) surface id: wall segments first, then landmark cylinders
    hit_t: np.ndarray  # (C, P) distance along the ray
    hit_z: np.ndarray  # (C, P) height of the hit on the surface


def _surface_hits(scene: _Scene, o: np.ndarray, d: np.ndarray, tan_pitch: np.ndarray) -> _Hits:
    """Intersect columns (unit directions ``d`` (C, 2) from ``o``) with walls and landmarks."""
    # rays x wall segments: o + t d = p + s (q - p)
    e = scene.seg_q - scene.seg_p  # (S, 2)
    w = scene.seg_p - o  # (S, 2)
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (C, S)
    safe = np.where(np.abs(denom) < EPS, np.inf, denom)
    t_seg = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / safe  # (C, S)
    s_seg = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / safe  # (C, S)
    t_seg = np.where((t_seg > EPS) & (s_seg >= 0.0) & (s_seg <= 1.0), t_seg, np.inf)

    # rays x landmark cylinders (nearest intersection in front of the camera)
    f = scene.cyl_c - o  # (L, 2)
    b = d @ f.T  # (C, L)
    disc = b**2 - ((f**2).sum(-1) - scene.cyl_r**2)[None, :]  # (C, L)
    t_cyl = b - np.sqrt(np.maximum(disc, 0.0))
    t_cyl = np.where((disc >= 0.0) & (t_cyl > EPS), t_cyl, np.inf)

    t_all = np.concatenate([t_seg, t_cyl], axis=1)  # (C, M)
    z_all = np.concatenate([scene.seg_z, scene.cyl_z], axis=0)  # (M, 2)
    full_all = np.concatenate([scene.seg_full, np.zeros(len(scene.cyl_r), bool)])  # (M,)

    # Only hits up to the first floor-to-ceiling wall can be seen; keep the nearest K per column.
    order = np.argsort(t_all, axis=1)  # (C, M)
    t_sorted = np.take_along_axis(t_all, order, axis=1)  # (C, M)
    blocking = full_all[order] & np.isfinite(t_sorted)  # (C, M)
    first_block = np.where(blocking.any(1), blocking.argmax(1), t_all.shape[1] - 1)  # (C,)
    k = int(first_block.max()) + 1
    order, t_k = order[:, :k], t_sorted[:, :k]  # (C, K)

    finite_t = np.where(np.isfinite(t_k), t_k, 0.0)  # misses are masked below; avoid inf * 0
    z = CAMERA_HEIGHT_M + finite_t[:, :, None] * tan_pitch[:, None, :]  # (C, K, P) ray height at each hit
    z_lo, z_hi = z_all[order][..., 0], z_all[order][..., 1]  # (C, K)
    covers = np.isfinite(t_k)[:, :, None] & (z >= z_lo[:, :, None]) & (z <= z_hi[:, :, None])  # (C, K, P)
    hit_any = covers.any(1)  # (C, P)
    first = covers.argmax(1)  # (C, P) index into K of the nearest covering surface
    hit_surface = np.take_along_axis(order, first, axis=1)  # (C, P) surface ids
    hit_t = np.take_along_axis(t_k, first, axis=1)  # (C, P)
    hit_z = np.take_along_axis(z, first[:, None, :], axis=1)[:, 0, :]  # (C, P) height on the surface
    return _Hits(hit_any, hit_surface, hit_t, hit_z)


def _directions(headings: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(headings), np.cos(headings)], axis=-1)  # (C, 2) unit directions


def landmark_ids(scene: _Scene, origin: tuple[float, float], headings: np.ndarray,
                 tan_pitch: np.ndarray) -> np.ndarray:
    """Index (into ``house.landmarks``) of the landmark each pixel shows, or -1: int (C, P).

    The same intersections as :func:`cast`, so a landmark's pixels here are exactly its pixels in
    the rendered image.
    """
    hits = _surface_hits(scene, np.asarray(origin, float), _directions(headings), tan_pitch)
    walls = len(scene.seg_full)
    return np.where(hits.hit_any & (hits.hit_surface >= walls), hits.hit_surface - walls, -1)


def cast(scene: _Scene, origin: tuple[float, float], headings: np.ndarray, tan_pitch: np.ndarray) -> np.ndarray:
    """Colours of the pixels of ``len(headings)`` columns.

    ``headings`` (C,) radians clockwise from +y; ``tan_pitch`` (C, P) tangent of each pixel's
    vertical angle (positive up). Returns float RGB (C, P, 3).
    """
    o = np.asarray(origin, float)  # (2,)
    d = _directions(headings)
    hits = _surface_hits(scene, o, d, tan_pitch)
    hit_any, hit_surface, hit_t, hit_z = hits.hit_any, hits.hit_surface, hits.hit_t, hits.hit_z
    rgb_all = np.concatenate([scene.seg_rgb, scene.cyl_rgb], axis=0)  # (M, 3)
    shaded_all = np.concatenate([np.ones(len(scene.seg_full), bool), np.zeros(len(scene.cyl_r), bool)])

    # floor (looking down) or ceiling (looking up) where no surface covers the pixel
    down = tan_pitch < 0  # (C, P)
    t_floor = np.where(down, CAMERA_HEIGHT_M / np.maximum(-tan_pitch, EPS), 0.0)  # (C, P)
    fx = o[0] + t_floor * d[:, None, 0]  # (C, P)
    fy = o[1] + t_floor * d[:, None, 1]
    gx, gy = scene.floor_raster.shape
    ix = np.clip(((fx - scene.floor_origin[0]) / FLOOR_RASTER_M).astype(np.intp), 0, gx - 1)  # (C, P)
    iy = np.clip(((fy - scene.floor_origin[1]) / FLOOR_RASTER_M).astype(np.intp), 0, gy - 1)
    tile = ((np.floor(fx / FLOOR_TILE_M) + np.floor(fy / FLOOR_TILE_M)) % 2) * 2 - 1  # (C, P) in {-1, 1}
    t_ceiling = np.where(down, 0.0, (WALL_HEIGHT_M - CAMERA_HEIGHT_M) / np.maximum(tan_pitch, EPS))  # (C, P)

    # One palette (surfaces, room floors, ceiling) and one brightness per pixel: the (C, P, 3)
    # colour array is built once at the end, the costly part of the per-pixel stage otherwise.
    n_surf = len(rgb_all)
    palette = np.concatenate([rgb_all, scene.floor_rgb, np.asarray([CEILING_RGB], float)])  # (M + R + 2, 3)
    background = np.where(down, n_surf + scene.floor_raster[ix, iy], len(palette) - 1)  # (C, P)
    index = np.where(hit_any, hit_surface, background)  # (C, P)
    wall_shade = _shade(hit_t) * np.where(hit_z < BASEBOARD_M, BASEBOARD_SHADE, 1.0)  # (C, P)
    surface_shade = np.where(shaded_all[hit_surface], wall_shade, 1.0)  # landmarks are flat colour
    background_shade = np.where(down, (1.0 + FLOOR_TILE_CONTRAST * tile) * _shade(t_floor), _shade(t_ceiling))
    brightness = np.where(hit_any, surface_shade, background_shade)  # (C, P)
    return palette[index] * brightness[..., None]  # (C, P, 3)


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def _view_rays(cfg: RenderConfig) -> tuple[np.ndarray, np.ndarray]:
    """Column headings (12·W,) and pixel pitch tangents (12·W, 3·H) of the 36 discrete views."""
    W, H = cfg.view_width, cfg.view_height
    focal = (H / 2) / math.tan(math.radians(cfg.vfov_deg) / 2)  # pixels
    u = np.arange(W) + 0.5 - W / 2  # (W,) right of the optical axis
    v = H / 2 - (np.arange(H) + 0.5)  # (H,) above the optical axis
    col_offset = np.arctan2(u, focal)  # (W,)
    headings = (np.arange(VIEWS_PER_ROW)[:, None] * VIEW_STEP_RAD + col_offset[None, :]).reshape(-1)  # (12·W,)
    # vertical angle of pixel (x, y) relative to the optical axis, then per elevation row
    pixel_pitch = np.arctan2(v[None, :], np.hypot(u, focal)[:, None])  # (W, H)
    elevations = (np.arange(VIEW_ROWS) - HORIZON_ROW) * VIEW_STEP_RAD  # (3,)
    pitch = elevations[None, :, None] + pixel_pitch[:, None, :]  # (W, 3, H)
    tan_pitch = np.tile(np.tan(pitch).reshape(W, VIEW_ROWS * H), (VIEWS_PER_ROW, 1))  # (12·W, 3·H)
    return headings, tan_pitch


def _as_views(pixels: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    """(12·W, 3·H, ...) column-major pixels → (36, H, W, ...) views, index ``12·row + col``."""
    W, H = cfg.view_width, cfg.view_height
    tail = pixels.shape[2:]
    pixels = pixels.reshape(VIEWS_PER_ROW, W, VIEW_ROWS, H, *tail)  # (col, x, row, y, ...)
    order = (2, 0, 3, 1, *range(4, 4 + len(tail)))
    return pixels.transpose(order).reshape(NUM_VIEWS, H, W, *tail)  # (row·12 + col, y, x, ...)


def render_views(scene: _Scene, vp: Viewpoint, cfg: RenderConfig) -> np.ndarray:
    """The 36 discrete views of ``vp``: uint8 (36, H, W, 3), index ``12·row + col``."""
    headings, tan_pitch = _view_rays(cfg)
    return _to_uint8(_as_views(cast(scene, (vp.x, vp.y), headings, tan_pitch), cfg))


def view_landmark_ids(scene: _Scene, vp: Viewpoint, cfg: RenderConfig) -> np.ndarray:
    """Per pixel of each of the 36 views of ``vp``, the landmark it shows (-1: none): int (36, H, W)."""
    headings, tan_pitch = _view_rays(cfg)
    return _as_views(landmark_ids(scene, (vp.x, vp.y), headings, tan_pitch), cfg)


def render_skybox(scene: _Scene, vp: Viewpoint, cfg: RenderConfig) -> np.ndarray:
    """MatterSim's ``{vp}_skybox_small.jpg`` layout: six square 90° faces side by side.

    Order: up, the four sides centred at headings 0°, 90°, 180°, 270° (so the side faces read as a
    left-to-right 360° strip), down. The up/down faces continue the heading-0° face when the camera
    is tilted up/down by 90° (their right edge points to heading 90°). Returns uint8 (S, 6·S, 3).
    """
    S = cfg.skybox_face
    focal = S / 2  # 90° field of view
    u = np.arange(S) + 0.5 - S / 2  # (S,) right of the optical axis
    v = S / 2 - (np.arange(S) + 0.5)  # (S,) above it
    # side faces: a level pinhole, for which one heading per column and one pitch per pixel is exact
    sides_heading = (
        np.arange(SKYBOX_SIDES)[:, None] * SKYBOX_SIDE_STEP_RAD + np.arctan2(u, focal)[None, :]
    ).reshape(-1)
    sides_tan = np.tile(v[None, :] / np.hypot(u, focal)[:, None], (SKYBOX_SIDES, 1))  # (4·S, S)
    sides = cast(scene, (vp.x, vp.y), sides_heading, sides_tan)  # (4·S, S, 3)
    sides = sides.reshape(SKYBOX_SIDES, S, S, 3).transpose(2, 0, 1, 3).reshape(S, SKYBOX_SIDES * S, 3)  # (y, x, rgb)

    # up/down faces: each pixel looks along its own heading; world +x = heading 90°, +y = heading 0°
    uu, vv = np.meshgrid(u, v)  # (S, S) indexed [y, x]
    faces = []
    for sign in (1.0, -1.0):  # up: image top toward heading 180°; down: toward heading 0°
        dx, dy = uu, -sign * vv  # (S, S) horizontal offset of each pixel's ray
        heading = np.arctan2(dx, dy).reshape(-1)  # (S·S,)
        tan = (sign * focal / np.maximum(np.hypot(dx, dy), EPS)).reshape(-1)  # (S·S,)
        faces.append(_cast_pixels(scene, (vp.x, vp.y), heading, tan, SKYBOX_SIDES * S).reshape(S, S, 3))
    return _to_uint8(np.concatenate([faces[0], sides, faces[1]], axis=1))  # (S, 6·S, 3)


def _cast_pixels(scene: _Scene, origin: tuple[float, float], heading: np.ndarray, tan_pitch: np.ndarray,
                 bins: int) -> np.ndarray:
    """Colours of pixels with arbitrary headings (N,) and pitch tangents (N,): float RGB (N, 3).

    A ray costs far more than a pixel in :func:`cast`, so pixels are grouped into ``bins`` heading
    sectors that share one ray each (an error of at most half a sector, 0.7° for 256 bins).
    """
    sector = (np.floor(np.mod(heading, 2 * math.pi) / (2 * math.pi) * bins).astype(np.intp)) % bins  # (N,)
    order = np.argsort(sector, kind="stable")  # (N,)
    sorted_sector = sector[order]
    counts = np.bincount(sorted_sector, minlength=bins)  # (bins,)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])  # (bins,)
    rank = np.arange(len(order)) - starts[sorted_sector]  # (N,) slot within the sector
    tans = np.zeros((bins, int(counts.max())))  # (bins, slots); padding looks at the horizon, unused
    tans[sorted_sector, rank] = tan_pitch[order]
    centres = (np.arange(bins) + 0.5) / bins * 2 * math.pi  # (bins,)
    colours = cast(scene, origin, centres, tans)  # (bins, slots, 3)
    out = np.empty((len(order), 3))
    out[order] = colours[sorted_sector, rank]
    return out
