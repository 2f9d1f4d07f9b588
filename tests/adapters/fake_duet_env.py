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


# --- REVERIE: DUET's ``reverie/env.py`` ``ReverieObjectNavBatch`` surface ------------------------------

VIEW_W, VIEW_H = 640, 480


def make_boxes(graphs: dict[str, nx.Graph], seed: int = 0, objects_per_scan: int = 5) -> dict[str, dict]:
    """A ``BBoxes.json``-shaped dict: each object seen from its home viewpoint and some neighbours
    (1-3 views each, boxes inside 640 x 480), one object per scan listed but visible nowhere, and
    viewpoints that see no object at all (no key, or an empty entry, as the real file has both)."""
    rng = random.Random(seed)
    boxes: dict[str, dict] = {}
    for s, scan in enumerate(sorted(graphs)):
        g = graphs[scan]
        nodes = sorted(g)
        for k in range(objects_per_scan):
            obj_id = str(100 * (s + 1) + k)
            home = rng.choice(nodes)
            seen_from = [home] + [n for n in sorted(g.neighbors(home)) if rng.random() < 0.5]
            for vp in seen_from:
                views = sorted(rng.sample(range(NUM_VIEWS), rng.randint(1, 3)))
                bbox = []
                for _ in views:
                    w, h = rng.randint(10, 300), rng.randint(10, 200)
                    bbox.append([rng.randint(0, VIEW_W - w), rng.randint(0, VIEW_H - h), w, h])
                boxes.setdefault(f"{scan}_{vp}", {})[obj_id] = {"name": f"thing {obj_id}", "visible_pos": views,
                                                                "bbox2d": bbox}
        hidden = rng.choice(nodes)
        boxes.setdefault(f"{scan}_{hidden}", {})[str(100 * (s + 1) + 99)] = {"name": "hidden", "visible_pos": [],
                                                                               "bbox2d": []}
        boxes.setdefault(f"{scan}_{nodes[-1]}", {})
    return boxes


def obj2vps(boxes: dict[str, dict]) -> dict[str, list[str]]:
    """DUET's ``load_obj2vps``: ``{scan_objid: [viewpoints where it is visible]}``, in file order."""
    out: dict[str, list[str]] = {}
    for key, objects in boxes.items():
        scan, vp = key.split("_")
        for obj_id, info in objects.items():
            if info["visible_pos"]:
                out.setdefault(f"{scan}_{obj_id}", []).append(vp)
    return out


class FakeReverieEnv(FakeDuetEnv):
    """DUET's REVERIE env: observations add ``obj_ids`` (the objects its feature file lists at the
    viewpoint: here every visible one, in ``obj_id_type``), privileged ``gt_obj_id`` (the annotation's
    int), ``gt_end_vps`` and ``distance`` to the nearest of them; ``eval_metrics`` is a replica of its
    ``eval_metrics`` / ``_eval_item`` (``pred_objid`` read with ``item.get``, compared as ``str``)."""

    def __init__(self, batch_size: int = 4, n_episodes: int = 10, seed: int = 0, strip_privileged: bool = False,
                 obj_id_type: type = str, scan_prefix: str = "rscan", name: str = "val_unseen",
                 test_split: bool = False) -> None:
        # Viewpoint ids without '_': BBoxes.json keys are '{scan}_{vp}', split on '_' (DUET's load_obj2vps).
        super().__init__(batch_size, 0, seed, strip_privileged, None, scan_prefix, name)
        self.graphs = {s: nx.relabel_nodes(g, {n: n.replace("_", "x") for n in g}) for s, g in self.graphs.items()}
        self.env = FakeEnvBatch(self.graphs, batch_size)
        self.shortest_paths = {s: dict(nx.all_pairs_dijkstra_path(g)) for s, g in self.graphs.items()}
        self.shortest_distances = {s: dict(nx.all_pairs_dijkstra_path_length(g)) for s, g in self.graphs.items()}
        self.boxes = make_boxes(self.graphs, seed)
        self.obj2vps = obj2vps(self.boxes)
        self.obj_id_type = obj_id_type
        rng = random.Random(seed + 1)
        targets = sorted(self.obj2vps)
        self.data = []
        for k in range(n_episodes):
            scan_obj = targets[k % len(targets)]
            scan, obj_id = scan_obj.split("_")
            goal = self.obj2vps[scan_obj][0]
            start = rng.choice([vp for vp in sorted(self.graphs[scan]) if vp not in self.obj2vps[scan_obj]])
            path = nx.shortest_path(self.graphs[scan], start, goal, weight="weight")
            item = {"instr_id": f"{200 + k}_{obj_id}_0", "path_id": 200 + k, "scan": scan, "path": path,
                    "objId": int(obj_id), "heading": rng.randrange(VIEWS_PER_ROW) * VIEW_STEP_RAD,
                    "instruction": f"find the {obj_id} near {goal[-4:]} number {k}"}
            item["end_vps"] = self.obj2vps[scan_obj]
            if test_split:  # DUET's construct_instrs for a test item: id '{id}_{j}', objId None, no end_vps
                item.update(instr_id=f"{200 + k}_0", objId=None, path=path[:1])
                del item["end_vps"]
            self.data.append(item)
        self.gt_trajs = {x["instr_id"]: (x["scan"], x["path"], x["objId"]) for x in self.data
                         if x["objId"] is not None}

    def write_boxes(self, path) -> str:
        import json

        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.boxes, f)
        return str(path)

    def visible_ids(self, scan: str, vp: str) -> list[str]:
        return [o for o, info in self.boxes.get(f"{scan}_{vp}", {}).items() if info["visible_pos"]]

    def _get_obs(self) -> list[dict]:
        obs = []
        for ob, item in zip(super()._get_obs(), self.batch):
            scan, vp = ob["scan"], ob["viewpoint"]
            ob["obj_ids"] = [self.obj_id_type(o) for o in self.visible_ids(scan, vp)]
            if not self.strip_privileged:
                ob["gt_end_vps"] = item.get("end_vps", [])
                ob["gt_obj_id"] = item["objId"]
                ob["distance"] = min((self.shortest_distances[scan][vp][g] for g in ob["gt_end_vps"]), default=0)
            obs.append(ob)
        return obs

    def eval_metrics(self, preds: list[dict]) -> tuple[dict[str, float], dict[str, list]]:
        return duet_reverie_eval_metrics(preds, self.gt_trajs, self.obj2vps, self.shortest_distances)


def duet_reverie_eval_metrics(preds: list[dict], gt_trajs: dict, obj2vps: dict[str, list[str]],
                              shortest_distances: dict) -> tuple[dict[str, float], dict[str, list]]:
    """A replica of DUET's REVERIE ``eval_metrics`` / ``_eval_item``: ``gt_trajs`` = ``{instr_id: (scan,
    path, objId)}``; ``pred_objid`` read with ``item.get`` (absent = None) and compared as ``str``."""
    metrics: dict[str, list] = {}
    for p in preds:
        scan, gt_path, gt_objid = gt_trajs[p["instr_id"]]
        dist = shortest_distances[scan]
        path = [vp for hop in p["trajectory"] for vp in hop]
        assert gt_path[0] == path[0]
        length = sum(dist[a][b] for a, b in zip(path[:-1], path[1:]))
        gt_length = sum(dist[a][b] for a, b in zip(gt_path[:-1], gt_path[1:]))
        goals = set(obj2vps[f"{scan}_{gt_objid}"])
        weight = gt_length / max(length, gt_length, 0.01)
        success = float(path[-1] in goals)
        rgs = str(p.get("pred_objid", None)) == str(gt_objid)
        scores = {"action_steps": len(p["trajectory"]) - 1, "trajectory_steps": len(path) - 1,
                  "trajectory_lengths": length, "success": success,
                  "oracle_success": float(any(x in goals for x in path)), "spl": success * weight,
                  "rgs": rgs, "rgspl": rgs * weight}
        for key, value in scores.items():
            metrics.setdefault(key, []).append(value)
        metrics.setdefault("instr_id", []).append(p["instr_id"])

    def mean(key: str) -> float:
        values = metrics.get(key, [])
        return sum(values) / len(values) if values else float("nan")

    avg = {"action_steps": mean("action_steps"), "steps": mean("trajectory_steps"),
           "lengths": mean("trajectory_lengths"), "sr": 100 * mean("success"),
           "oracle_sr": 100 * mean("oracle_success"), "spl": 100 * mean("spl"), "rgs": 100 * mean("rgs"),
           "rgspl": 100 * mean("rgspl")}
    return avg, metrics


class LargestObjectFrontier(FrontierAgent):
    """:class:`FrontierAgent` that grounds: the visible object whose largest box is largest (first on ties)."""

    name = "frontier_grounding"
    grounds_objects = True

    def ground_batch(self, observations, indices=None):
        out = []
        for ob in observations:
            best = max(ob.objects, key=lambda o: (lambda b: b[2] * b[3])(o.largest()[1]), default=None)
            out.append(None if best is None else best.obj_id)
        return out


def largest_object(boxes: dict[str, dict], scan: str, vp: str) -> str | None:
    """:class:`LargestObjectFrontier`'s answer at ``vp``, computed from the boxes dict directly."""
    best, best_area = None, -1.0
    for obj_id, info in boxes.get(f"{scan}_{vp}", {}).items():
        if not info["visible_pos"]:
            continue
        area = max(w * h for _, _, w, h in info["bbox2d"])
        if area > best_area:
            best, best_area = obj_id, area
    return best
