"""DUET-shaped observation dicts → the plugin's typed :class:`~tagavlm_plugin.agent_api.Observation`.

DUET's ``R2RNavBatch._get_obs`` (and the built-in harness's, and MapGPT's) returns one dict per
batch element; this is the only place that knows its key names:

- ``viewpoint``, ``position``, ``heading``, ``elevation``, ``instr_id``, ``scan``, ``instruction``:
  the fields of the same name; ``viewIndex``: ``view_index``;
- ``candidate[k]`` (``viewpointId``, ``position``, ``pointId``, ``heading``, ``elevation``,
  ``distance``): ``candidates[k] = CandidateView(viewpoint, position, view_index, heading,
  elevation, distance)``;
- privileged ``gt_path``, ``distance``: ``ground_truth_path``, ``goal_distance`` (privileged agents only);
- REVERIE: ``obj_ids`` (DUET's: the ids of the objects visible from the viewpoint) and
  ``obj_sightings`` (ours: ``{obj_id: [[view_index, [x, y, w, h]], ...]}``, boxes in 640 x 480
  view pixels): ``objects`` (``None`` without ``obj_ids``; an id without sightings has
  ``sightings=()``, as DUET's dicts carry none); privileged ``gt_obj_id``, ``gt_end_vps``:
  ``target_object``, ``goal_viewpoints``.

``navigableLocations``, ``instr_encoding``, ``feature`` and ``path_id`` have no field: no agent of
this project reads them. Importing ``harness_adapters`` registers :func:`from_duet` with
:func:`tagavlm_plugin.agent_api.register_observation_converter`, so a DUET dict passed straight to
an agent's ``act`` is converted too.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from numbers import Integral
from typing import Any

from tagavlm_plugin.agent_api import (
    PRIVILEGED_KEYS,
    CandidateView,
    ObjectView,
    Observation,
    register_observation_converter,
)

CANDIDATES_KEY = "candidate"
OBJ_IDS_KEY = "obj_ids"
OBJ_SIGHTINGS_KEY = "obj_sightings"


def visible_observation(ob: Mapping, privileged: bool = False) -> dict:
    """A shallow copy of a native observation that an evaluation-mode agent may read.

    The one privileged-key filter of every harness loop: ``PRIVILEGED_KEYS`` are removed unless
    the agent declares ``requires_privileged``.
    """
    if privileged:
        return dict(ob)
    return {k: v for k, v in ob.items() if k not in PRIVILEGED_KEYS}


def _candidate(ob: Mapping, k: int, cand: Mapping) -> CandidateView:
    try:
        return CandidateView(viewpoint=cand["viewpointId"], position=cand["position"],
                             view_index=int(cand["pointId"]), heading=cand.get("heading"),
                             elevation=cand.get("elevation"), distance=cand.get("distance"))
    except KeyError as exc:
        raise KeyError(f"observation {ob.get('instr_id', '?')}: {CANDIDATES_KEY}[{k}] lacks key "
                       f"{exc.args[0]!r}") from None


def _obj_id(ob: Mapping, key: str, value: Any) -> str:
    """An object id as a string (DUET's may be numpy strings or integers)."""
    if isinstance(value, bool) or not isinstance(value, (str, Integral)):
        raise ValueError(f"observation {ob.get('instr_id', '?')}: {key} must hold object ids (str), "
                         f"got {value!r:.40}")
    return str(value)


def _sighting(ob: Mapping, where: str, sighting: Any) -> tuple[int, tuple[float, float, float, float]]:
    try:
        view, box = sighting
        if isinstance(view, bool) or not isinstance(view, Integral) or len(box) != 4:
            raise ValueError
        return int(view), tuple(float(v) for v in box)
    except (TypeError, ValueError):
        raise ValueError(f"observation {ob.get('instr_id', '?')}: {where} must be [view_index, [x, y, w, h]], "
                         f"got {sighting!r:.60}") from None


def _objects(ob: Mapping) -> tuple[ObjectView, ...] | None:
    """``objects`` from ``obj_ids`` and ``obj_sightings`` (``None`` when ``obj_ids`` is absent)."""
    ids = ob.get(OBJ_IDS_KEY)
    if ids is None:
        return None
    name = ob.get("instr_id", "?")
    if isinstance(ids, (str, Mapping)) or not isinstance(ids, Iterable):
        raise ValueError(f"observation {name}: {OBJ_IDS_KEY} must be a list of object ids, got {ids!r:.60}")
    ids = [_obj_id(ob, f"{OBJ_IDS_KEY}[{k}]", v) for k, v in enumerate(ids)]
    sightings = ob.get(OBJ_SIGHTINGS_KEY) or {}
    if not isinstance(sightings, Mapping):
        raise ValueError(f"observation {name}: {OBJ_SIGHTINGS_KEY} must map object ids to sightings, "
                         f"got {type(sightings).__name__}")
    by_id = {_obj_id(ob, OBJ_SIGHTINGS_KEY, k): v for k, v in sightings.items()}
    unknown = sorted(set(by_id) - set(ids))
    if unknown:
        raise KeyError(f"observation {name}: {OBJ_SIGHTINGS_KEY} names objects not in {OBJ_IDS_KEY}: "
                       f"{', '.join(unknown[:5])}")
    objects = []
    for obj_id in ids:
        seen = by_id.get(obj_id, ())
        if isinstance(seen, (str, Mapping)) or not isinstance(seen, Iterable):
            raise ValueError(f"observation {name}: {OBJ_SIGHTINGS_KEY}[{obj_id!r}] must be a list of "
                             f"[view_index, [x, y, w, h]], got {seen!r:.60}")
        objects.append(ObjectView(obj_id, tuple(_sighting(ob, f"{OBJ_SIGHTINGS_KEY}[{obj_id!r}][{k}]", s)
                                                for k, s in enumerate(seen))))
    return tuple(objects)


def from_duet(ob: Any, privileged: bool = False) -> Observation | None:
    """The :class:`Observation` of a DUET-shaped dict (``None`` for anything that is not a mapping).

    Only ``viewpoint`` is required; absent keys become ``None`` (the agent names what it needs).
    Privileged keys are read only with ``privileged=True``.
    """
    if isinstance(ob, Observation) or not isinstance(ob, Mapping):
        return None
    try:
        viewpoint = ob["viewpoint"]
    except KeyError:
        raise KeyError(f"observation {ob.get('instr_id', '?')} lacks key 'viewpoint' (has: {sorted(ob)})") from None
    cands = ob.get(CANDIDATES_KEY)
    candidates = None if cands is None else tuple(_candidate(ob, k, c) for k, c in enumerate(cands))
    instr_id = ob.get("instr_id")
    view_index = ob.get("viewIndex")
    ground_truth = ob.get("gt_path") if privileged else None
    goals = ob.get("gt_end_vps") if privileged else None
    target = ob.get("gt_obj_id") if privileged else None
    return Observation(
        viewpoint=viewpoint, position=ob.get("position"), candidates=candidates,
        instr_id=None if instr_id is None else str(instr_id), scan=ob.get("scan"),
        heading=ob.get("heading"), elevation=ob.get("elevation"),
        view_index=None if view_index is None else int(view_index), instruction=ob.get("instruction"),
        ground_truth_path=None if ground_truth is None else tuple(ground_truth),
        goal_distance=ob.get("distance") if privileged else None,
        objects=_objects(ob),
        goal_viewpoints=None if goals is None else tuple(goals),
        target_object=None if target is None else _obj_id(ob, "gt_obj_id", target),
    )


register_observation_converter(from_duet)
