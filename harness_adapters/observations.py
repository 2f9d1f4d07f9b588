"""DUET-shaped observation dicts → the plugin's typed :class:`~tagavlm_plugin.agent_api.Observation`.

DUET's ``R2RNavBatch._get_obs`` (and the built-in harness's, and MapGPT's) returns one dict per
batch element; this is the only place that knows its key names:

- ``viewpoint``, ``position``, ``heading``, ``elevation``, ``instr_id``, ``scan``, ``instruction``:
  the fields of the same name; ``viewIndex``: ``view_index``;
- ``candidate[k]`` (``viewpointId``, ``position``, ``pointId``, ``heading``, ``elevation``,
  ``distance``): ``candidates[k] = CandidateView(viewpoint, position, view_index, heading,
  elevation, distance)``;
- privileged ``gt_path``, ``distance``: ``ground_truth_path``, ``goal_distance`` (privileged agents only).

``navigableLocations``, ``instr_encoding``, ``feature`` and ``path_id`` have no field: no agent of
this project reads them. Importing ``harness_adapters`` registers :func:`from_duet` with
:func:`tagavlm_plugin.agent_api.register_observation_converter`, so a DUET dict passed straight to
an agent's ``act`` is converted too.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from tagavlm_plugin.agent_api import (
    PRIVILEGED_KEYS,
    CandidateView,
    Observation,
    register_observation_converter,
)

CANDIDATES_KEY = "candidate"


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
    return Observation(
        viewpoint=viewpoint, position=ob.get("position"), candidates=candidates,
        instr_id=None if instr_id is None else str(instr_id), scan=ob.get("scan"),
        heading=ob.get("heading"), elevation=ob.get("elevation"),
        view_index=None if view_index is None else int(view_index), instruction=ob.get("instruction"),
        ground_truth_path=None if ground_truth is None else tuple(ground_truth),
        goal_distance=ob.get("distance") if privileged else None,
    )


register_observation_converter(from_duet)
