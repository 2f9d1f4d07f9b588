"""The online topological map an agent builds while it navigates.

The map knows graphs, not tokens. Each :meth:`TopoMap.update` says "the agent now stands at
``viewpoint`` and sees these navigable neighbours"; the map records

* nodes of three kinds: *visited* (history), the *current* node, and *candidates* (observed,
  never visited);
* undirected edges current→candidate weighted by the 3-D Euclidean distance in metres;
* for every node, the discrete view (0..35) in which it was seen from each visited node;
* node-to-node distances with DUET ``FloydGraph`` semantics: the shortest path over the
  observed graph whose *intermediate* nodes are all visited (the agent can only plan through
  places it has been; a candidate is a dead end until it is visited).

Prompt order (and therefore prompt ids, 1..N, with 0 = stop) is :meth:`TopoMap.node_order`:
visited nodes in order of first visit with the current node moved last, then candidates in order
of first observation. The authors ordered visited nodes by first *observation*, which puts the
current node in the wrong slot after a backtrack; ordering by visit avoids that.

Beside the exact distances, the map keeps the distances DUET's ``FloydGraph`` reports (the authors'
evaluation used them; :meth:`TopoMap.floyd_distance_matrix`): an edge keeps its shortest weight,
and each time a node is stood on, ONE Floyd step runs with it as the intermediate, over the nodes
known then. Paths that a later edge would shorten through an earlier node are never revisited, so
FloydGraph can overestimate (e.g. when visibility is one-way); pairs it never connected read
:data:`FLOYD_UNREACHABLE_M`, its default.

Distances are maintained incrementally (at most O(K²) per update for K nodes so far, no rebuild).
When node ``k`` becomes visited and brings new edges (all of them incident to ``k``):

1. its own row is relaxed through its neighbours: ``D[k, y] = min(w(k, y), min_n w(k, n) + D[n, y])``
   over visited neighbours ``n`` — a shortest path leaving ``k`` never returns to it, so after the
   first hop it uses only old edges and old visited intermediates;
2. a Floyd step with ``k`` as the new intermediate: ``D = min(D, D[:, k] + D[k, :])`` — a shortest
   path either avoids ``k`` (old value) or passes through it once.
"""
from __future__ import annotations

import copy as _copy
import math
from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np

UNREACHABLE_DISTANCE_M = 200.0
"""What :meth:`TopoMap.distance_matrix` reports for node pairs with no path through visited nodes.

Finite so that the STAR-Att bias never becomes inf/NaN, representable exactly in float16 (whose
largest finite value is 65504: DUET's ``95959595`` overflows), and larger than any geodesic
distance inside one Matterport3D building (the longest shortest path over all 90 R2R navigation
graphs is 116.5 m), so "unreachable" still reads as "farther than anything reachable"."""

FLOYD_UNREACHABLE_M = 95959595.0
"""DUET ``FloydGraph``'s distance for a pair it has no path for (its dict default), kept as is
under the authors' profile (it overflows fp16; ``star_attention.sanitize_distances`` caps it)."""

NodeKind = Literal["visited", "current", "candidate"]

_FORMAT_VERSION = 1
"""Version of the :meth:`TopoMap.to_dict` layout; bumped when the layout changes."""

_INITIAL_CAPACITY = 32
"""Rows preallocated for the distance matrix; it doubles when full (amortised O(1) growth)."""


@dataclass(frozen=True)
class CandidateObs:
    """A navigable neighbour observed from the current viewpoint.

    ``view_index`` is the discrete view (``12·row + col``, see ``constants``) in which the
    neighbour is seen from the observing viewpoint (``agent_api.CandidateView.view_index``).
    """

    viewpoint: str
    position: tuple[float, float, float] | np.ndarray
    view_index: int

    def __post_init__(self) -> None:
        if not isinstance(self.viewpoint, str) or not self.viewpoint:
            raise ValueError(f"CandidateObs.viewpoint must be a non-empty string, got {self.viewpoint!r}")
        _as_position(self.position, f"CandidateObs({self.viewpoint}).position")
        if isinstance(self.view_index, bool) or not isinstance(self.view_index, (int, np.integer)):
            raise ValueError(f"CandidateObs({self.viewpoint}).view_index must be an int, got {self.view_index!r}")


def _as_position(position: Any, where: str) -> np.ndarray:
    """``position`` as a float64 (3,) array, or ValueError naming ``where``."""
    try:
        arr = np.asarray(position, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: expected 3 numbers (x, y, z), got {position!r}") from exc
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: expected 3 finite numbers (x, y, z), got {position!r}")
    return arr


class TopoMap:
    """The graph observed so far in one episode; see the module docstring for the semantics."""

    def __init__(self) -> None:
        self._index: dict[str, int] = {}  # viewpoint -> row/column of the distance matrix
        self._ids: list[str] = []  # row -> viewpoint, in order of first observation
        self._positions: list[np.ndarray] = []
        self._adjacency: dict[str, dict[str, float]] = {}  # observed edges, insertion order
        self._visit_order: list[str] = []  # first visit order
        self._stands: list[str] = []  # every update's viewpoint, revisits included (FloydGraph's step order)
        self._visit_rank: dict[str, int] = {}
        self._current: str | None = None
        # node -> {from_viewpoint: view_index}; ordered by visit rank on read
        self._seen_from: dict[str, dict[str, int]] = {}
        self._dist = np.full((_INITIAL_CAPACITY, _INITIAL_CAPACITY), np.inf)  # (C, C) metres
        # DUET FloydGraph semantics (see the module docstring); diagonal kept at inf as its table does.
        self._floyd = np.full((_INITIAL_CAPACITY, _INITIAL_CAPACITY), np.inf)  # (C, C) metres

    # ------------------------------------------------------------------ building the map
    def update(
        self, viewpoint: str, position: Sequence[float] | np.ndarray, candidates: Sequence[CandidateObs]
    ) -> None:
        """The agent arrived at ``viewpoint`` (now current and visited) and observes ``candidates``.

        A candidate equal to ``viewpoint`` itself (a simulator may list the current viewpoint) and
        repeated candidates are ignored. Positions of already known nodes keep their first value.
        Cost: O(K·deg + K²) for K nodes so far.
        """
        if not isinstance(viewpoint, str) or not viewpoint:
            raise ValueError(f"TopoMap.update: viewpoint must be a non-empty string, got {viewpoint!r}")
        k = self._add_node(viewpoint, _as_position(position, f"TopoMap.update({viewpoint}).position"))
        here = self._positions[k]
        for cand in candidates:
            if not isinstance(cand, CandidateObs):
                raise TypeError(
                    f"TopoMap.update({viewpoint}): candidates must be CandidateObs, got {type(cand).__name__}"
                )
            if cand.viewpoint == viewpoint:
                continue
            c = self._add_node(cand.viewpoint, _as_position(cand.position, f"CandidateObs({cand.viewpoint}).position"))
            self._seen_from[cand.viewpoint].setdefault(viewpoint, int(cand.view_index))
            weight = float(np.linalg.norm(self._positions[c] - here))
            old = self._adjacency[viewpoint].get(cand.viewpoint, math.inf)
            if weight < old:  # DUET keeps the shortest of repeated edges
                self._adjacency[viewpoint][cand.viewpoint] = weight
                self._adjacency[cand.viewpoint][viewpoint] = weight
            self._floyd_edge(k, c, weight)
        if viewpoint not in self._visit_rank:
            self._visit_rank[viewpoint] = len(self._visit_order)
            self._visit_order.append(viewpoint)
        self._current = viewpoint
        self._stands.append(viewpoint)
        self._relax_through(viewpoint)
        self._floyd_step(k)

    def _floyd_edge(self, a: int, b: int, weight: float) -> None:
        """FloydGraph ``add_edge``: the edge lowers the pair's distance if shorter (a path or an edge)."""
        if weight < self._floyd[a, b]:
            self._floyd[a, b] = self._floyd[b, a] = weight

    def _floyd_step(self, k: int) -> None:
        """FloydGraph ``update(k)``: one relaxation through ``k`` over every known pair.

        Entries involving ``k`` cannot change in the pass (its own diagonal is inf), so the
        element order of DUET's double loop does not matter and one vectorised minimum equals it.
        """
        n = len(self._ids)
        f = self._floyd[:n, :n]  # (K, K) view
        np.minimum(f, f[:, k : k + 1] + f[k : k + 1, :], out=f)  # (K, 1) + (1, K) -> (K, K)
        np.fill_diagonal(f, np.inf)

    def _add_node(self, viewpoint: str, position: np.ndarray) -> int:
        idx = self._index.get(viewpoint)
        if idx is not None:
            return idx
        idx = len(self._ids)
        if idx == self._dist.shape[0]:
            grown = np.full((2 * idx, 2 * idx), np.inf)
            grown[:idx, :idx] = self._dist
            self._dist = grown
            grown_floyd = np.full((2 * idx, 2 * idx), np.inf)
            grown_floyd[:idx, :idx] = self._floyd
            self._floyd = grown_floyd
        self._index[viewpoint] = idx
        self._ids.append(viewpoint)
        self._positions.append(position)
        self._adjacency[viewpoint] = {}
        self._seen_from[viewpoint] = {}
        self._dist[idx, idx] = 0.0
        return idx

    def _relax_through(self, viewpoint: str) -> None:
        """Make ``viewpoint`` (just visited, edges added) an allowed intermediate; O(K·deg + K²)."""
        n = len(self._ids)
        d = self._dist[:n, :n]  # (K, K) view
        k = self._index[viewpoint]
        # 1. Row of k through its neighbours: the first hop is any observed edge; the rest of a
        #    simple path from k stays in the old graph with old visited intermediates.
        row = np.full(n, np.inf)  # (K,)
        row[k] = 0.0
        for nb, weight in self._adjacency[viewpoint].items():
            j = self._index[nb]
            row[j] = min(row[j], weight)
            if nb in self._visit_rank and nb != viewpoint:
                np.minimum(row, weight + d[j], out=row)
        np.minimum(row, d[k], out=row)  # keep older, possibly shorter, routes (revisits)
        d[k, :] = row
        d[:, k] = row
        # 2. Floyd step with k as the intermediate.
        np.minimum(d, d[:, k : k + 1] + d[k : k + 1, :], out=d)  # (K, 1) + (1, K) -> (K, K)

    # ------------------------------------------------------------------ node sets and order
    @property
    def current(self) -> str | None:
        """The node the agent stands on (None before the first update)."""
        return self._current

    @property
    def visited(self) -> list[str]:
        """Visited nodes in order of first visit, with the current node moved last."""
        if self._current is None:
            return []
        return [vp for vp in self._visit_order if vp != self._current] + [self._current]

    def visited_by_observation(self) -> list[str]:
        """Visited nodes (the current one included) in order of first observation, the authors' order:
        DUET's ``GraphMap.node_positions`` keys that are visited. The current node is not moved."""
        return [vp for vp in self._ids if vp in self._visit_rank]

    @property
    def history(self) -> list[str]:
        """Visited nodes other than the current one, in order of first visit."""
        return self.visited[:-1]

    @property
    def candidates(self) -> list[str]:
        """Observed, never visited nodes in order of first observation."""
        return [vp for vp in self._ids if vp not in self._visit_rank]

    def node_order(self, by_observation: bool = False) -> list[str]:
        """Prompt order: visited (current last) then candidates. Prompt id of ``order[i]`` is ``i + 1``.

        ``by_observation``: visited nodes in order of first observation instead (the authors' order,
        :meth:`visited_by_observation`), candidates unchanged.
        """
        visited = self.visited_by_observation() if by_observation else self.visited
        return visited + self.candidates

    def kind(self, viewpoint: str) -> NodeKind:
        """``"current"``, ``"visited"`` or ``"candidate"``; KeyError naming an unknown node."""
        self._require(viewpoint)
        if viewpoint == self._current:
            return "current"
        return "visited" if viewpoint in self._visit_rank else "candidate"

    def is_visited(self, viewpoint: str) -> bool:
        """True for visited nodes, the current one included."""
        return viewpoint in self._visit_rank

    def __contains__(self, viewpoint: object) -> bool:
        return viewpoint in self._index

    def __len__(self) -> int:
        return len(self._ids)

    def position(self, viewpoint: str) -> np.ndarray:
        """The node's (x, y, z) in metres, as first observed (a copy)."""
        return self._positions[self._require(viewpoint)].copy()

    def neighbours(self, viewpoint: str) -> dict[str, float]:
        """Observed edges of ``viewpoint``: neighbour -> metres, in order of observation."""
        self._require(viewpoint)
        return dict(self._adjacency[viewpoint])

    def candidate_views(self, viewpoint: str, by_observation: bool = False) -> list[tuple[str, int]]:
        """``(from_viewpoint, view_index)`` for every visited node that saw ``viewpoint``, in visit order
        (``by_observation``: in the observers' order of first observation, as the authors do)."""
        self._require(viewpoint)
        seen = self._seen_from[viewpoint]
        if by_observation:
            return sorted(seen.items(), key=lambda item: self._index[item[0]])
        return sorted(seen.items(), key=lambda item: self._visit_rank[item[0]])

    # ------------------------------------------------------------------ distances and paths
    def distance(self, a: str, b: str) -> float:
        """Metres from ``a`` to ``b`` through visited intermediates; ``math.inf`` when unreachable."""
        return float(self._dist[self._require(a), self._require(b)])

    def distance_matrix(
        self, order: Sequence[str] | None = None, unreachable: float = UNREACHABLE_DISTANCE_M
    ) -> np.ndarray:
        """(N, N) float64 metres between ``order`` (default :meth:`node_order`); 0 on the diagonal.

        Unreachable pairs get ``unreachable`` (default :data:`UNREACHABLE_DISTANCE_M`), never inf.
        """
        return self._submatrix(self._dist, order, unreachable)

    def floyd_distance_matrix(self, order: Sequence[str] | None = None) -> np.ndarray:
        """(N, N) float64 metres between ``order`` as DUET's ``FloydGraph.distance`` gives them: 0 on the
        diagonal, :data:`FLOYD_UNREACHABLE_M` for pairs it never connected (see the module docstring)."""
        return self._submatrix(self._floyd, order, FLOYD_UNREACHABLE_M)

    def _submatrix(self, table: np.ndarray, order: Sequence[str] | None, unreachable: float) -> np.ndarray:
        """(N, N) copy of ``table`` between ``order`` (default :meth:`node_order`): non-finite entries read
        ``unreachable``, the diagonal 0."""
        if order is None:
            order = self.node_order()
        idx = np.array([self._require(vp) for vp in order], dtype=np.int64)  # (N,)
        sub = table[np.ix_(idx, idx)].copy()  # (N, N)
        sub[~np.isfinite(sub)] = unreachable
        np.fill_diagonal(sub, 0.0)
        return sub

    def path_to(self, target: str) -> list[str]:
        """Hops from the current node (excluded) to ``target`` (included) along observed edges.

        Every intermediate hop is a visited node; ``[]`` when ``target`` is the current node.
        ValueError names an unknown or unreachable target.
        """
        if self._current is None:
            raise ValueError("TopoMap.path_to: the map is empty (call update() first)")
        if target not in self._index:
            raise ValueError(f"TopoMap.path_to: unknown target viewpoint {target!r}")
        t = self._index[target]
        d = self._dist
        if not np.isfinite(d[self._index[self._current], t]):
            raise ValueError(f"TopoMap.path_to: {target!r} is unreachable from {self._current!r} through visited nodes")
        path: list[str] = []
        node = self._current
        while node != target:
            # Bellman step: the best admissible next hop (the target, or a visited node).
            # Weights are positive, so the remaining distance strictly decreases: no loops.
            best, best_cost = None, math.inf
            for nb, weight in self._adjacency[node].items():
                if nb != target and nb not in self._visit_rank:
                    continue
                cost = weight + d[self._index[nb], t]
                if cost < best_cost:
                    best, best_cost = nb, cost
            if best is None or len(path) > len(self._ids):
                raise RuntimeError(f"TopoMap.path_to: inconsistent distances while routing to {target!r}")
            path.append(best)
            node = best
        return path

    def _require(self, viewpoint: str) -> int:
        idx = self._index.get(viewpoint)
        if idx is None:
            raise KeyError(f"viewpoint {viewpoint!r} is not in the topological map")
        return idx

    # ------------------------------------------------------------------ snapshots
    def copy(self) -> "TopoMap":
        """An independent snapshot (training replays branch from intermediate states)."""
        return _copy.deepcopy(self)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able description of the graph state (distances are recomputed on load).

        ``stands`` (every update's viewpoint, in order) is written only when it differs from
        ``visit_order``, i.e. when the walk revisited a node: the FloydGraph distances depend on it.
        """
        state = {
            "version": _FORMAT_VERSION,
            "nodes": [
                {"viewpoint": vp, "position": [float(x) for x in pos]} for vp, pos in zip(self._ids, self._positions)
            ],
            "visit_order": list(self._visit_order),
            "current": self._current,
            "edges": [
                [a, b, w] for a in self._ids for b, w in self._adjacency[a].items() if self._index[a] < self._index[b]
            ],
            "seen_from": {
                vp: [[src, idx] for src, idx in self._seen_from[vp].items()] for vp in self._ids if self._seen_from[vp]
            },
        }
        if self._stands != self._visit_order:
            state["stands"] = list(self._stands)
        return state

    @classmethod
    def from_dict(cls, state: dict[str, Any]) -> "TopoMap":
        """Rebuild a map from :meth:`to_dict` output; ValueError names a malformed key.

        Both distance tables equal the original map's bit for bit: they are replayed stand by stand
        (``stands``, else ``visit_order``; :meth:`_replay`). A snapshot written before ``stands``
        existed that revisited a node lost its stand order: its exact distances are right up to
        the summation order, its FloydGraph ones are approximate.
        """
        if not isinstance(state, dict):
            raise ValueError(f"TopoMap.from_dict: expected a dict, got {type(state).__name__}")
        for key in ("version", "nodes", "visit_order", "current", "edges", "seen_from"):
            if key not in state:
                raise ValueError(f"TopoMap.from_dict: missing key {key!r}")
        if state["version"] != _FORMAT_VERSION:
            raise ValueError(
                f"TopoMap.from_dict: unsupported version {state['version']!r} (expected {_FORMAT_VERSION})"
            )
        topo = cls()
        for i, node in enumerate(state["nodes"]):
            try:
                vp, pos = node["viewpoint"], node["position"]
            except (KeyError, TypeError) as exc:
                raise ValueError(f"TopoMap.from_dict: nodes[{i}] needs 'viewpoint' and 'position'") from exc
            topo._add_node(vp, _as_position(pos, f"TopoMap.from_dict: nodes[{i}].position"))
        for i, edge in enumerate(state["edges"]):
            try:
                a, b, w = edge
            except (TypeError, ValueError) as exc:
                raise ValueError(f"TopoMap.from_dict: edges[{i}] must be [a, b, metres], got {edge!r}") from exc
            for vp in (a, b):
                if vp not in topo._index:
                    raise ValueError(f"TopoMap.from_dict: edges[{i}] names unknown viewpoint {vp!r}")
            topo._adjacency[a][b] = float(w)
            topo._adjacency[b][a] = float(w)
        for vp, views in state["seen_from"].items():
            if vp not in topo._index:
                raise ValueError(f"TopoMap.from_dict: seen_from names unknown viewpoint {vp!r}")
            topo._seen_from[vp] = {str(src): int(idx) for src, idx in views}
        for vp in state["visit_order"]:
            if vp not in topo._index:
                raise ValueError(f"TopoMap.from_dict: visit_order names unknown viewpoint {vp!r}")
            topo._visit_rank[vp] = len(topo._visit_order)
            topo._visit_order.append(vp)
        current = state["current"]
        if current is not None and current not in topo._visit_rank:
            raise ValueError(f"TopoMap.from_dict: current {current!r} is not in visit_order")
        if "stands" in state:
            stands = state["stands"]
            known = isinstance(stands, list) and all(isinstance(vp, str) and vp in topo._visit_rank for vp in stands)
            if not known or \
                    list(dict.fromkeys(stands)) != topo._visit_order or (stands and current != stands[-1]):
                raise ValueError("TopoMap.from_dict: stands must list visited viewpoints whose first "
                                 "occurrences are visit_order and whose last is current")
        else:  # no revisit recorded (or a snapshot older than `stands`: its last stand was at least at current)
            stands = list(topo._visit_order)
            if current is not None and stands and current != stands[-1]:
                stands.append(current)
        topo._replay(list(stands))
        topo._current = current
        return topo

    def _replay(self, stands: list[str]) -> None:
        """Both distance tables as :meth:`update` built them, rebuilt by replaying ``stands`` in order.

        Each stand adds the edges its viewpoint observed (``seen_from``; an edge no observation
        explains, as in a hand-made snapshot, enters at its endpoints' first stand), then runs the
        same row relaxation and Floyd steps as :meth:`update`, so both tables are bit-identical to the
        live map's (a minimum over the same values does not depend on the neighbours' order).
        """
        first_stand: dict[str, int] = {}
        for t, vp in enumerate(stands):
            first_stand.setdefault(vp, t)
        arrivals: dict[int, list[tuple[str, str, float]]] = {}
        for a, nbs in self._adjacency.items():
            for b, w in nbs.items():
                if self._index[a] > self._index[b]:
                    continue
                observed = [first_stand[src] for src, dst in ((a, b), (b, a))
                            if src in first_stand and src in self._seen_from[dst]]
                fallback = [first_stand[vp] for vp in (a, b) if vp in first_stand]
                when = min(observed or fallback or [len(stands)])
                arrivals.setdefault(when, []).append((a, b, w))
        final_adjacency = self._adjacency
        self._adjacency = {vp: {} for vp in self._ids}
        self._visit_order, self._visit_rank = [], {}  # visited status as it was at each stand
        for t, vp in enumerate(stands):
            for a, b, w in arrivals.get(t, []):
                self._adjacency[a][b] = self._adjacency[b][a] = w
                self._floyd_edge(self._index[a], self._index[b], w)
            if vp not in self._visit_rank:
                self._visit_rank[vp] = len(self._visit_order)
                self._visit_order.append(vp)
            self._current = vp
            self._relax_through(vp)
            self._floyd_step(self._index[vp])
        self._adjacency = final_adjacency
        self._stands = stands

    def __repr__(self) -> str:
        return (
            f"TopoMap(current={self._current!r}, visited={len(self._visit_order)}, "
            f"candidates={len(self.candidates)})"
        )
