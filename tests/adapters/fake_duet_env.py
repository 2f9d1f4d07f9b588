"""A small fake of DUET's ``R2RNavBatch`` (and MapGPT's variant), written from DESIGN.md §3.

It has the attributes and methods a DUET/MapGPT agent touches: ``batch_size``, ``reset_epoch``,
``reset``, ``_get_obs``, ``env.sims[i]`` (MatterSim-style ``newEpisode`` / ``makeAction`` /
``getState``), ``graphs``, ``shortest_paths``, ``shortest_distances`` and ``eval_metrics``, on a
procedural two-scan world. Candidates follow DUET's closed form (pointId = nearest view, idx =
position in the sorted navigable list of that view, first-appearance order over views 0..35).

``FrontierAgent`` is a scripted NavAgent that explores breadth-first over the graph it has
observed, so it often backtracks (multi-hop global actions) and stops after a few decisions.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Sequence

import networkx as nx

from tagavlm_plugin.agent_api import Action, Episode, NavAgent
from tagavlm_plugin.constants import HORIZON_ROW, NUM_VIEWS, SUCCESS_RADIUS_M, VIEW_STEP_RAD, VIEWS_PER_ROW

HALF_HFOV_RAD = math.radians(40.0)
"""Horizontal navigable half-angle of DUET's 60 deg x 640x480 camera."""
GRID_SPACING_M = 2.0


def _wrap(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    a = math.fmod(angle + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


def _view_angles(view: int) -> tuple[float, float]:
    return (view % VIEWS_PER_ROW) * VIEW_STEP_RAD, (view // VIEWS_PER_ROW - HORIZON_ROW) * VIEW_STEP_RAD


@dataclass
class Loc:
    viewpointId: str
    x: float
    y: float
    z: float
    rel_heading: float = 0.0
    rel_elevation: float = 0.0
    rel_distance: float = 0.0


@dataclass
class SimState:
    scanId: str
    location: Loc
    viewIndex: int
    heading: float
    elevation: float
    navigableLocations: list[Loc]
    step: int = 0


def make_world(seed: int = 0, rows: int = 3, cols: int = 4, scan_prefix: str = "scan") -> dict[str, nx.Graph]:
    """Two scans (``{scan_prefix}0``, ``{scan_prefix}1``) of jittered grid houses; a few edges
    removed, a few diagonals added."""
    rng = random.Random(seed)
    graphs = {}
    for s in range(2):
        scan = f"{scan_prefix}{s}"
        g = nx.Graph()
        for r in range(rows):
            for c in range(cols):
                vp = f"{scan}_vp{r}{c}"
                pos = (c * GRID_SPACING_M + rng.uniform(-0.4, 0.4), r * GRID_SPACING_M + rng.uniform(-0.4, 0.4),
                       1.5 + rng.uniform(-0.8, 0.8))
                g.add_node(vp, position=pos)
        for r in range(rows):
            for c in range(cols):
                a = f"{scan}_vp{r}{c}"
                for dr, dc in ((0, 1), (1, 0), (1, 1)):
                    if r + dr < rows and c + dc < cols:
                        if (dr, dc) == (1, 1) and rng.random() > 0.3:
                            continue
                        if (dr, dc) != (1, 1) and rng.random() < 0.15:
                            continue
                        b = f"{scan}_vp{r + dr}{c + dc}"
                        g.add_edge(a, b, weight=math.dist(g.nodes[a]["position"], g.nodes[b]["position"]))
        # keep it connected: chain the grid in row-major order where needed
        nodes = list(g.nodes)
        for a, b in zip(nodes, nodes[1:]):
            if not nx.has_path(g, a, b):
                g.add_edge(a, b, weight=math.dist(g.nodes[a]["position"], g.nodes[b]["position"]))
        graphs[scan] = g
    return graphs


class FakeSim:
    """One MatterSim simulator (batch 1) with discretised viewing angles."""

    def __init__(self, graphs: dict[str, nx.Graph]) -> None:
        self.graphs = graphs
        self.scan = ""
        self.vp = ""
        self.view = 0
        self.calls: list[tuple] = []

    def newEpisode(self, scans, vps, headings, elevations) -> None:
        self.calls.append(("newEpisode", scans[0], vps[0], headings[0], elevations[0]))
        self.scan, self.vp = scans[0], vps[0]
        if vps[0] not in self.graphs[scans[0]]:
            raise ValueError(f"unknown viewpoint {vps[0]}")
        col = int(math.floor(headings[0] / VIEW_STEP_RAD + 0.5)) % VIEWS_PER_ROW
        row = HORIZON_ROW + (1 if elevations[0] > math.radians(15) else -1 if elevations[0] < -math.radians(15) else 0)
        self.view = row * VIEWS_PER_ROW + col

    def makeAction(self, index, heading, elevation) -> None:
        self.calls.append(("makeAction", index[0], heading[0], elevation[0]))
        if index[0] and (heading[0] or elevation[0]):
            raise ValueError("move and turn in one makeAction")
        if index[0]:
            nav = self.navigable()
            self.vp = nav[index[0]].viewpointId
            return
        col = (self.view % VIEWS_PER_ROW + heading[0]) % VIEWS_PER_ROW
        row = min(max(self.view // VIEWS_PER_ROW + elevation[0], 0), NUM_VIEWS // VIEWS_PER_ROW - 1)
        self.view = row * VIEWS_PER_ROW + col

    def navigable(self, view: int | None = None) -> list[Loc]:
        return navigable_at(self.graphs[self.scan], self.vp, self.view if view is None else view)

    def getState(self) -> list[SimState]:
        g = self.graphs[self.scan]
        x, y, z = g.nodes[self.vp]["position"]
        h, e = _view_angles(self.view)
        return [SimState(self.scan, Loc(self.vp, x, y, z), self.view, h, e, self.navigable())]


def navigable_at(g: nx.Graph, vp: str, view: int) -> list[Loc]:
    """MatterSim's navigable list at a discrete view: self first, then by angular distance."""
    x, y, z = g.nodes[vp]["position"]
    h, e = _view_angles(view)
    out = []
    for j in g.neighbors(vp):
        jx, jy, jz = g.nodes[j]["position"]
        dx, dy, dz = jx - x, jy - y, jz - z
        rh = _wrap(math.atan2(dx, dy) - h)
        re = math.atan2(dz, math.hypot(dx, dy)) - e
        if abs(rh) <= HALF_HFOV_RAD:
            out.append(Loc(j, jx, jy, jz, rh, re, math.dist((x, y, z), (jx, jy, jz))))
    out.sort(key=lambda loc: math.hypot(loc.rel_heading, loc.rel_elevation))
    return [Loc(vp, x, y, z)] + out


def candidates(g: nx.Graph, scan: str, vp: str, cur_view: int, img_root: str | None) -> list[dict]:
    """DUET's candidate list (closed form of DESIGN §3)."""
    x, y, z = g.nodes[vp]["position"]
    best: dict[str, dict] = {}
    for ix in range(NUM_VIEWS):
        for k, loc in enumerate(navigable_at(g, vp, ix)[1:], start=1):
            d = math.hypot(loc.rel_heading, loc.rel_elevation)
            if loc.viewpointId not in best or d < best[loc.viewpointId]["_d"]:
                best.setdefault(loc.viewpointId, {})
                best[loc.viewpointId].update(_d=d, pointId=ix, idx=k, loc=loc)
    ch, ce = _view_angles(cur_view)
    out = []
    for j, c in best.items():
        loc = c["loc"]
        dx, dy, dz = loc.x - x, loc.y - y, loc.z - z
        H = math.atan2(dx, dy) % (2 * math.pi)
        E = math.atan2(dz, math.hypot(dx, dy))
        cand = {"viewpointId": j, "pointId": c["pointId"], "idx": c["idx"], "heading": H - ch,
                "elevation": E - ce, "scanId": scan, "position": (loc.x, loc.y, loc.z), "distance": loc.rel_distance}
        if img_root is not None:
            cand["image"] = f"{img_root}/{scan}/{vp}/{c['pointId']}.jpg"
        out.append(cand)
    return out


class FakeEnvBatch:
    def __init__(self, graphs: dict[str, nx.Graph], batch_size: int) -> None:
        self.sims = [FakeSim(graphs) for _ in range(batch_size)]

    def newEpisodes(self, scans, vps, headings) -> None:
        for sim, s, v, h in zip(self.sims, scans, vps, headings):
            sim.newEpisode([s], [v], [h], [0.0])

    def getStates(self) -> list[SimState]:
        return [sim.getState()[0] for sim in self.sims]


def make_episodes(graphs: dict[str, nx.Graph], n: int, seed: int = 1) -> list[dict]:
    """R2R-style items (one instruction each) with shortest-path ground truth."""
    rng = random.Random(seed)
    items = []
    for k in range(n):
        scan = sorted(graphs)[k % len(graphs)]
        nodes = sorted(graphs[scan])
        a, b = rng.sample(nodes, 2)
        path = nx.shortest_path(graphs[scan], a, b, weight="weight")
        items.append({"instr_id": f"{100 + k}_0", "path_id": 100 + k, "scan": scan, "path": path,
                      "heading": rng.randrange(VIEWS_PER_ROW) * VIEW_STEP_RAD,
                      "instruction": f"walk from {a[-4:]} to {b[-4:]} number {k}"})
    return items


class FakeDuetEnv:
    """DUET's ``R2RNavBatch`` surface. ``strip_privileged`` deletes gt_path/distance/path_id from obs.

    ``name`` is the split; envs of different ``scan_prefix`` share no scan (as DUET's train and
    val_unseen splits), so an agent holding one env's ``shortest_paths`` fails on the other.
    """

    def __init__(self, batch_size: int = 4, n_episodes: int = 10, seed: int = 0, strip_privileged: bool = False,
                 img_root: str | None = None, scan_prefix: str = "scan", name: str = "val_unseen") -> None:
        self.name = name
        self.graphs = make_world(seed, scan_prefix=scan_prefix)
        self.batch_size = batch_size
        self.data = make_episodes(self.graphs, n_episodes, seed + 1)
        self.env = FakeEnvBatch(self.graphs, batch_size)
        self.strip_privileged = strip_privileged
        self.img_root = img_root
        self.shortest_paths = {s: dict(nx.all_pairs_dijkstra_path(g)) for s, g in self.graphs.items()}
        self.shortest_distances = {s: dict(nx.all_pairs_dijkstra_path_length(g)) for s, g in self.graphs.items()}
        self.ix = 0
        self.batch: list[dict] = []
        self.reset_calls = 0

    def reset_epoch(self, shuffle: bool = False) -> None:
        self.ix = 0

    def _next_minibatch(self) -> None:
        # DUET wraps around at the end of the data, so the last batch repeats early instructions.
        batch = self.data[self.ix:self.ix + self.batch_size]
        if len(batch) < self.batch_size:
            self.ix = self.batch_size - len(batch)
            batch = batch + self.data[:self.ix]
        else:
            self.ix += self.batch_size
        self.batch = batch

    def reset(self) -> list[dict]:
        self.reset_calls += 1
        self._next_minibatch()
        self.env.newEpisodes([b["scan"] for b in self.batch], [b["path"][0] for b in self.batch],
                             [b["heading"] for b in self.batch])
        return self._get_obs()

    def _get_obs(self) -> list[dict]:
        obs = []
        for item, state in zip(self.batch, self.env.getStates()):
            g = self.graphs[state.scanId]
            ob = {
                "instr_id": item["instr_id"], "scan": state.scanId, "viewpoint": state.location.viewpointId,
                "viewIndex": state.viewIndex, "position": (state.location.x, state.location.y, state.location.z),
                "heading": state.heading, "elevation": state.elevation,
                "candidate": candidates(g, state.scanId, state.location.viewpointId, state.viewIndex, self.img_root),
                "navigableLocations": state.navigableLocations, "instruction": item["instruction"],
                "instr_encoding": [ord(ch) % 100 for ch in item["instruction"]],
                "gt_path": item["path"], "path_id": item["path_id"],
                "distance": self.shortest_distances[state.scanId][state.location.viewpointId][item["path"][-1]],
            }
            if self.strip_privileged:
                for key in ("gt_path", "distance", "path_id"):
                    del ob[key]
            obs.append(ob)
        return obs

    def eval_metrics(self, preds: list[dict]) -> tuple[dict[str, float], dict[str, list]]:
        by_id = {item["instr_id"]: item for item in self.data}
        metrics: dict[str, list] = {"instr_id": [], "nav_error": [], "success": [], "steps": []}
        for p in preds:
            item = by_id[p["instr_id"]]
            flat = [vp for hop in p["trajectory"] for vp in hop]
            ne = self.shortest_distances[item["scan"]][flat[-1]][item["path"][-1]]
            metrics["instr_id"].append(p["instr_id"])
            metrics["nav_error"].append(ne)
            metrics["success"].append(float(ne < SUCCESS_RADIUS_M))
            metrics["steps"].append(len(flat) - 1)
        n = max(len(preds), 1)
        avg = {"nav_error": sum(metrics["nav_error"]) / n, "sr": 100 * sum(metrics["success"]) / n,
               "steps": sum(metrics["steps"]) / n}
        return avg, metrics


@dataclass
class _Explorer:
    instruction: str
    decisions_left: int
    visited: list[str] = field(default_factory=list)
    frontier: list[str] = field(default_factory=list)
    edges: dict[str, list[str]] = field(default_factory=dict)


class FrontierAgent(NavAgent):
    """Breadth-first explorer over the observed graph: targets the oldest unvisited candidate.

    Stops after 2-5 decisions (fixed per instruction text), so batches mix episode lengths.
    Reads only ``viewpoint`` and ``candidate[*].viewpointId``.
    """

    name = "frontier"

    def __init__(self, max_decisions_per_episode: int = 5) -> None:
        self.max_per_episode = max_decisions_per_episode
        self.states: list[_Explorer] = []
        self.observed_keys: set[str] = set()

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self.states = [_Explorer(e.instruction, 2 + sum(map(ord, e.instruction)) % (self.max_per_episode - 1))
                       for e in episodes]

    def act_batch(self, observations: Sequence[dict], indices: Sequence[int] | None = None) -> list[Action]:
        indices = list(range(len(observations))) if indices is None else list(indices)
        out = []
        for ob, i in zip(observations, indices):
            self.observed_keys.update(ob)
            st = self.states[i]
            here = ob["viewpoint"]
            if here not in st.visited:
                st.visited.append(here)
            if here in st.frontier:
                st.frontier.remove(here)
            st.edges[here] = [c["viewpointId"] for c in ob["candidate"]]
            for c in st.edges[here]:
                if c not in st.visited and c not in st.frontier:
                    st.frontier.append(c)
            st.decisions_left -= 1
            if st.decisions_left < 0 or not st.frontier:
                out.append(Action.stop_here())
                continue
            out.append(Action.move(self._path(st, here, st.frontier[0])))
        return out

    @staticmethod
    def _path(st: _Explorer, start: str, target: str) -> list[str]:
        """BFS where only visited nodes are expanded (intermediates must be visited)."""
        parent = {start: None}
        queue = [start]
        while queue:
            node = queue.pop(0)
            if node == target:
                break
            for nxt in st.edges.get(node, []):
                if nxt not in parent:
                    parent[nxt] = node
                    queue.append(nxt)
        path = []
        node = target
        while node != start:
            path.append(node)
            node = parent[node]
        return path[::-1]
