"""A MatterSim-free R2R batch environment with DUET's contract.

``R2RBatchEnv`` mirrors DUET's ``R2RNavBatch``: ``env.data`` (episode dicts), ``env.batch``,
``reset()`` → one observation dict per batch element (all keys of DUET's ``_get_obs`` except
``feature``), ``env.env.sims[i]`` MatterSim-style simulators, ``env.shortest_paths``,
``env.shortest_distances`` and ``env.eval_metrics(preds)``. Code written against DUET's
``env.env.sims[i].newEpisode(...)`` / ``getState()[0].navigableLocations`` runs unchanged.

With ``object_boxes`` (a ``datasets.reverie.ObjectBoxes``: REVERIE's ``BBoxes.json``) every
observation also lists the objects visible from its viewpoint, ``obj_ids`` (DUET's key, file order)
and ``obj_sightings`` (``{obj_id: [[view_index, [x, y, w, h]], ...]}``, 640 x 480 view pixels); an
episode with a target object (``obj_id``, and ``goal_viewpoints`` from
``datasets.reverie.load_reverie_episodes``) adds DUET's privileged ``gt_obj_id`` and ``gt_end_vps``,
and its ``distance`` is the geodesic distance to the nearest goal viewpoint (DUET's REVERIE env;
goals off the graph are ignored). ``gt_trajs`` / ``eval_item`` stay R2R's: a dataset module scores.

The simulator is MatterSim in discretised mode without rendering: a state is (scan, viewpoint,
view index); headings snap to 30 degrees, elevation to the three rows. Images are referenced by
(scan, viewpoint, pointId) and loaded elsewhere (image stores), never here.
"""
from __future__ import annotations

import math
import random
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from tagavlm_plugin.constants import HORIZON_ROW, NUM_VIEWS, VIEW_STEP_RAD, VIEWS_PER_ROW

from .candidates import Location, make_candidates, navigable_locations_at_view, view_elevation, view_heading
from .connectivity import Connectivity, ScanGraph
from .episodes import load_episodes, snap_heading
from .metrics import aggregate, episode_metrics

if TYPE_CHECKING:
    from ..datasets.reverie import ObjectBoxes

ELEVATION_ROWS = NUM_VIEWS // VIEWS_PER_ROW


def snap_elevation(elevation: float) -> int:
    """Row of a continuous elevation: -30 deg below -15 deg, +30 deg above +15 deg, else horizon."""
    half = VIEW_STEP_RAD / 2
    if elevation < -half:
        return HORIZON_ROW - 1
    if elevation > half:
        return HORIZON_ROW + 1
    return HORIZON_ROW


@dataclass
class SimState:
    """MatterSim's ``SimState`` fields that navigation code reads."""

    scanId: str
    location: Location
    viewIndex: int
    heading: float
    elevation: float
    navigableLocations: list[Location]
    step: int = 0

    @property
    def viewpointId(self) -> str:
        return self.location.viewpointId


class Sim:
    """One discretised MatterSim simulator (batch size 1, list arguments like MatterSim's API)."""

    def __init__(self, connectivity: Connectivity) -> None:
        self.connectivity = connectivity
        self._scan: str | None = None
        self._viewpoint: str | None = None
        self._view_index = HORIZON_ROW * VIEWS_PER_ROW
        self._step = 0

    def newEpisode(self, scanIds: Sequence[str], viewpointIds: Sequence[str], headings: Sequence[float],
                   elevations: Sequence[float]) -> None:
        """Teleport to a viewpoint; heading and elevation snap to the nearest discrete view."""
        if not (len(scanIds) == len(viewpointIds) == len(headings) == len(elevations) == 1):
            raise ValueError("Sim is a batch-of-one simulator: pass one-element lists")
        graph = self.connectivity.graph(scanIds[0])
        graph.check_viewpoint(viewpointIds[0])
        _, col = snap_heading(float(headings[0]))
        row = snap_elevation(float(elevations[0]))
        self._scan, self._viewpoint = scanIds[0], viewpointIds[0]
        self._view_index = row * VIEWS_PER_ROW + col
        self._step = 0

    def _require_episode(self) -> None:
        if self._scan is None:
            raise RuntimeError("call newEpisode before makeAction/getState")

    def makeAction(self, index: Sequence[int], heading: Sequence[int], elevation: Sequence[int]) -> None:
        """MatterSim discretised actions: move to ``navigableLocations[index]``, turn by ±1 view, tilt ±1 row."""
        self._require_episode()
        idx, dh, de = int(index[0]), int(heading[0]), int(elevation[0])
        if idx:
            locations = self.getState()[0].navigableLocations
            if not 0 <= idx < len(locations):
                raise ValueError(f"makeAction index {idx} out of range: {len(locations)} navigable locations")
            self._viewpoint = locations[idx].viewpointId
        col = (self._view_index % VIEWS_PER_ROW + dh) % VIEWS_PER_ROW
        row = min(max(self._view_index // VIEWS_PER_ROW + de, 0), ELEVATION_ROWS - 1)
        self._view_index = row * VIEWS_PER_ROW + col
        self._step += 1

    def getState(self) -> list[SimState]:
        self._require_episode()
        graph = self.connectivity.graph(self._scan)
        heading, elevation = view_heading(self._view_index), view_elevation(self._view_index)
        locations = navigable_locations_at_view(graph, self._viewpoint, self._view_index)
        return [SimState(self._scan, locations[0], self._view_index, heading, elevation, locations, self._step)]

    @property
    def scan(self) -> str | None:
        return self._scan

    @property
    def viewpoint(self) -> str | None:
        return self._viewpoint

    @property
    def view_index(self) -> int:
        return self._view_index


@dataclass
class EnvBatch:
    """DUET's ``EnvBatch``: the list of simulators, ``env.env.sims``."""

    sims: list[Sim] = field(default_factory=list)

    def newEpisodes(self, scan_ids: Sequence[str], viewpoint_ids: Sequence[str], headings: Sequence[float]) -> None:
        for sim, scan, vp, heading in zip(self.sims, scan_ids, viewpoint_ids, headings):
            sim.newEpisode([scan], [vp], [heading], [0.0])

    def getStates(self) -> list[tuple[SimState, None]]:
        """``(state, feature)`` pairs like DUET; features are not part of this harness."""
        return [(sim.getState()[0], None) for sim in self.sims]


class R2RBatchEnv:
    """DUET-compatible batch env over R2R episodes on the real (or synthetic) navigation graphs."""

    def __init__(self, data_dir: str | Path, split: str, batch_size: int = 1, seed: int = 0,
                 connectivity: Connectivity | None = None, episodes: list[dict] | None = None,
                 object_boxes: ObjectBoxes | None = None) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.data_dir = Path(data_dir)
        self.split = split
        self.name = split
        self.batch_size = batch_size
        self.object_boxes = object_boxes
        """The objects visible from each viewpoint (a grounding task such as REVERIE); ``None`` elsewhere."""
        self.connectivity = connectivity or Connectivity(self.data_dir)
        self.data: list[dict] = (
            episodes if episodes is not None else load_episodes(self.data_dir, split, self.connectivity)
        )
        self.by_instr_id = {item["instr_id"]: item for item in self.data}
        self.gt_trajs = {item["instr_id"]: (item["scan"], item["path"]) for item in self.data
                         if "distance" in item or len(item["path"]) > 1}
        self.scans = sorted({item["scan"] for item in self.data})
        self.shortest_paths = self.connectivity.shortest_paths
        self.shortest_distances = self.connectivity.shortest_distances
        self.graphs = self.connectivity.graphs
        self.env = EnvBatch([Sim(self.connectivity) for _ in range(batch_size)])
        self.rng = random.Random(seed)
        self.ix = 0
        self.batch: list[dict] = []

    @property
    def sims(self) -> list[Sim]:
        return self.env.sims

    def size(self) -> int:
        return len(self.data)

    def reset_epoch(self, shuffle: bool = False) -> None:
        if shuffle:
            self.rng.shuffle(self.data)
        self.ix = 0

    def _next_minibatch(self) -> None:
        """DUET's wrap-around batching: a short last batch is filled from the start of the data."""
        batch = self.data[self.ix:self.ix + self.batch_size]
        if len(batch) < self.batch_size:
            self.ix = self.batch_size - len(batch)
            batch = batch + self.data[:self.ix]
        else:
            self.ix += self.batch_size
        self.batch = batch

    def reset(self, batch: list[dict] | None = None) -> list[dict]:
        """Start the next batch (or ``batch``, up to ``batch_size`` episodes) and return observations."""
        if batch is None:
            self._next_minibatch()
        else:
            if not 0 < len(batch) <= self.batch_size:
                raise ValueError(f"reset(batch) needs 1..{self.batch_size} episodes, got {len(batch)}")
            self.batch = list(batch)
        for sim, item in zip(self.env.sims, self.batch):
            sim.newEpisode([item["scan"]], [item["path"][0]], [item["heading"]], [0.0])
        return self._get_obs()

    def observation(self, i: int) -> dict:
        """DUET's observation dict of batch element ``i`` (all keys but ``feature``)."""
        item = self.batch[i]
        sim = self.env.sims[i]
        state = sim.getState()[0]
        graph = self.connectivity.graph(state.scanId)
        obs = {
            "instr_id": item["instr_id"],
            "scan": state.scanId,
            "viewpoint": state.location.viewpointId,
            "viewIndex": state.viewIndex,
            "position": state.location.point,
            "heading": state.heading,
            "elevation": state.elevation,
            "candidate": make_candidates(graph, state.location.viewpointId, state.viewIndex),
            "navigableLocations": state.navigableLocations,
            "instruction": item["instruction"],
            # Token ids from DUET's R2R_{split}_enc.json; None when the split has no encodings.
            "instr_encoding": item.get("instr_encoding"),
            "gt_path": item["path"],
            "path_id": item["path_id"],
        }
        if item["instr_id"] in self.gt_trajs:
            # Geodesic distance to the goal; privileged, as in DUET.
            obs["distance"] = graph.distance(state.location.viewpointId, item["path"][-1])
        if self.object_boxes is not None:
            self._add_objects(obs, item, graph)
        return obs

    def _add_objects(self, obs: dict, item: dict, graph: ScanGraph) -> None:
        """REVERIE's keys (see the module docstring) of the observation ``obs`` of episode ``item``."""
        visible = self.object_boxes.visible(obs["scan"], obs["viewpoint"])
        obs["obj_ids"] = list(visible)
        obs["obj_sightings"] = {obj_id: [[s.view_index, list(s.box)] for s in obj.sightings]
                                for obj_id, obj in visible.items()}
        if "obj_id" in item:
            goals = item["goal_viewpoints"]
            obs["gt_obj_id"] = item["obj_id"]
            obs["gt_end_vps"] = list(goals)
            obs["distance"] = min((graph.distance(obs["viewpoint"], vp) for vp in goals if vp in graph),
                                  default=math.inf)

    def _get_obs(self) -> list[dict]:
        return [self.observation(i) for i in range(len(self.batch))]

    def teleport(self, i: int, viewpoint: str, view_index: int) -> None:
        """Move batch element ``i`` to ``viewpoint`` facing view ``view_index`` (DUET's move)."""
        sim = self.env.sims[i]
        sim.newEpisode([sim.scan], [viewpoint], [view_heading(view_index)], [view_elevation(view_index)])

    def eval_item(self, instr_id: str, trajectory: Sequence[Sequence[str]]) -> dict[str, float]:
        scan, gt_path = self.gt_trajs[instr_id]
        return episode_metrics(self.shortest_distances[scan], trajectory, gt_path)

    def eval_metrics(self, preds: Sequence[dict]) -> tuple[dict[str, float], dict[str, list]]:
        """DUET's ``eval_metrics``: ``(averages with DUET keys, per-episode lists)``."""
        per_episode = defaultdict(list)
        scores = []
        for item in preds:
            instr_id = item["instr_id"]
            if instr_id not in self.gt_trajs:
                raise KeyError(f"instr_id {instr_id!r} has no ground truth in split {self.split}")
            score = self.eval_item(instr_id, item["trajectory"])
            scores.append(score)
            for k, v in score.items():
                per_episode[k].append(v)
            per_episode["instr_id"].append(instr_id)
        return aggregate(scores), dict(per_episode)

