"""A recorded episode for the prompt golden files: six viewpoints, five steps, one backtrack.

Layout (metres, z = 0)::

    D(0,3) ---- E(3,3)
    |           |
    A(0,0) ---- B(3,0) ---- C(6,0)
                            |
                            F(6,-3)

Walk: A -> B -> C -> (global action back along C, B) A -> D. The view indices are the discrete
views (``12·row + col``, horizon row) in which each neighbour is seen, per DESIGN §3's heading rule.
"""
from __future__ import annotations

from tagavlm_plugin.topo_map import CandidateObs, TopoMap

INSTRUCTION = "Walk past the sofa to the end of the hall,\n then turn back and wait by the  front door. "

POSITIONS = {
    "vpA": (0.0, 0.0, 0.0),
    "vpB": (3.0, 0.0, 0.0),
    "vpC": (6.0, 0.0, 0.0),
    "vpD": (0.0, 3.0, 0.0),
    "vpE": (3.0, 3.0, 0.0),
    "vpF": (6.0, -3.0, 0.0),
}
# viewpoint -> [(neighbour, view_index)]: heading 0 = +y (view 12), 90° = +x (15), 180° (18), 270° (21).
NEIGHBOURS = {
    "vpA": [("vpB", 15), ("vpD", 12)],
    "vpB": [("vpA", 21), ("vpC", 15), ("vpE", 12)],
    "vpC": [("vpB", 21), ("vpF", 18)],
    "vpD": [("vpA", 18), ("vpE", 15)],
    "vpE": [("vpD", 21), ("vpB", 18)],
    "vpF": [("vpC", 12)],
}
WALK = ["vpA", "vpB", "vpC", "vpA", "vpD"]


def observe(topo: TopoMap, viewpoint: str) -> None:
    candidates = [CandidateObs(vp, POSITIONS[vp], ix) for vp, ix in NEIGHBOURS[viewpoint]]
    topo.update(viewpoint, POSITIONS[viewpoint], candidates)


def recorded_maps() -> list[TopoMap]:
    """Snapshots of the map after each step of :data:`WALK`."""
    topo, out = TopoMap(), []
    for vp in WALK:
        observe(topo, vp)
        out.append(topo.copy())
    return out
