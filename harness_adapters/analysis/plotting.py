"""Pictures of navigation episodes and metrics: top-down episode maps and a metrics bar chart.

A top-down map shows one episode on its scan's navigation graph (positions from connectivity,
metres, seen from above with +y up): graph edges and nodes in grey, the ground-truth path in
green, the agent's path as arrows, hops that go back to a node the agent had already visited
(TagaVLM's backtracking global actions) dashed in red, the start, the goal with its 3 m success
circle, and where the agent stopped. On an object-goal dataset (REVERIE) success is stopping where
the target object is visible, not a radius: the viewpoints that see it (the episode's
``goal_viewpoints``) are drawn as goals of their own, in the legend with the object's id, and no
circle. Matterport scans have several floors, so only the nodes on the floors the episode touches
are drawn (see :data:`FLOOR_MARGIN_M`).

matplotlib is an optional dependency (``pip install tagavlm-plugin[plot]``); it is imported
lazily with the non-interactive Agg backend so plotting works on headless machines.

    from harness_adapters.analysis.plotting import EpisodeMap, plot_episode_map
    plot_episode_map(EpisodeMap(...), "runs/x/report/episode_0.png")
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from tagavlm_plugin.constants import SUCCESS_RADIUS_M
from tagavlm_plugin.errors import read_json_file, read_text_file

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.figure import Figure

Position = tuple[float, float, float]

FLOOR_MARGIN_M = 1.0
"""Nodes whose height is within this many metres of the episode's lowest/highest node are drawn;
a Matterport storey is about 3 m, so this keeps the episode's floors and hides the others."""
FIGURE_SIZE_IN = (6.4, 6.4)
"""Episode map size in inches (640 x 640 pixels at :data:`DEFAULT_DPI`)."""
DEFAULT_DPI = 100
MAP_MARGIN_M = 1.5
"""Blank border around the drawn nodes, so markers at the edge are not clipped."""
BACKTRACK_OFFSET_FRACTION = 0.015
"""Backtracking arrows are drawn this fraction of the map's extent to the side of the edge."""
INSTRUCTION_WRAP_CHARS = 90
"""Instruction text in the title is wrapped at this width and cut after :data:`INSTRUCTION_MAX_LINES`."""
INSTRUCTION_MAX_LINES = 3

COLOURS = {
    "graph": "#b8b8b8",
    "ground_truth": "#2ca02c",
    "agent": "#1f77b4",
    "backtrack": "#d62728",
    "start": "#000000",
    "goal": "#ff9f1c",
    "stop": "#1f77b4",
    "target_views": "#9467bd",
}
"""Colour of each picture element (also used by the legend)."""

SUCCESS_LABELS = frozenset({"SR", "OSR", "RGS"})
"""Per-episode metrics that are success flags rather than quantities."""

BAR_METRICS = ("TL", "NE", "OSR", "SR", "SPL", "nDTW")
"""Metrics shown by :func:`plot_metrics_bars`, in display order."""


def _pyplot() -> Any:
    """matplotlib.pyplot with the Agg backend, or an ImportError that says how to install it."""
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "plotting needs matplotlib: pip install 'tagavlm-plugin[plot]' (or pip install matplotlib)"
        ) from exc
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


@dataclass(frozen=True)
class Hop:
    """One move of the agent between two viewpoints; ``backtrack`` when ``target`` was visited before."""

    source: str
    target: str
    backtrack: bool


@dataclass(frozen=True)
class EpisodeMap:
    """Everything one top-down picture needs, as plain data.

    ``agent_path`` is DUET's nested format, ``[[start], [viewpoints of decision 1], ...]``; a flat
    list of viewpoints is accepted too (see :func:`nested_path`).
    """

    instr_id: str
    scan: str
    positions: Mapping[str, Position]
    """Viewpoint id -> (x, y, z) metres, for every included viewpoint of the scan."""
    edges: Sequence[tuple[str, str]]
    """Undirected navigation-graph edges of the scan."""
    gt_path: Sequence[str]
    agent_path: Sequence[Sequence[str]]
    instruction: str = ""
    metrics: Mapping[str, float] = field(default_factory=dict)
    """Per-episode metrics shown under the title (e.g. ``{"NE": 1.2, "SR": 100.0}``)."""
    goal_viewpoints: Sequence[str] = ()
    """Object-goal episodes (REVERIE): the viewpoints from which the target object is visible (those
    off the scan's graph are not drawn); empty for viewpoint goals (R2R, R4R)."""
    target_object: str | None = None
    """The target object's id (REVERIE), named in the legend."""
    pred_obj_id: str | None = None
    """The object the agent named when it stopped (REVERIE; None: none)."""

    def __post_init__(self) -> None:
        if not self.gt_path:
            raise ValueError(f"episode {self.instr_id}: gt_path is empty")
        if not self.agent_path or not self.agent_path[0]:
            raise ValueError(f"episode {self.instr_id}: agent_path has no start viewpoint")
        for name, path in (("gt_path", self.gt_path), ("agent_path", flatten_path(self.agent_path))):
            missing = [vp for vp in path if vp not in self.positions]
            if missing:
                raise ValueError(
                    f"episode {self.instr_id}: {name} viewpoint {missing[0]} has no position in scan {self.scan}"
                )


def nested_path(trajectory: Sequence[Any]) -> list[list[str]]:
    """A trajectory in any of the harness formats as DUET's nested decision list.

    Accepts DUET's nested ``[[start], [vp, ...], ...]``, the leaderboard's flat
    ``[[vp, heading, elevation], ...]`` and a flat list of viewpoint ids. Flat formats carry no
    decision boundaries, so each hop becomes its own decision (backtracking is still found, since
    it is defined by revisits).
    """
    if not trajectory:
        raise ValueError("trajectory is empty")
    first = trajectory[0]
    if isinstance(first, str):
        return [[vp] for vp in trajectory]
    if (isinstance(first, (list, tuple)) and len(first) == 3
            and isinstance(first[0], str) and not isinstance(first[1], str)):
        # leaderboard triples [vp, heading, elevation]; consecutive repeats are turns in place
        out: list[list[str]] = []
        for step in trajectory:
            if not out or out[-1][0] != step[0]:
                out.append([str(step[0])])
        return out
    nested = [[str(vp) for vp in decision] for decision in trajectory]
    if len(nested[0]) != 1:
        raise ValueError(f"nested trajectory must start with [start_viewpoint], got {nested[0]!r}")
    return nested


def flatten_path(agent_path: Sequence[Sequence[str]]) -> list[str]:
    """Viewpoints in the order the agent stood on them, consecutive repeats removed."""
    flat: list[str] = []
    for decision in agent_path:
        for vp in decision:
            if not flat or flat[-1] != vp:
                flat.append(vp)
    return flat


def agent_hops(agent_path: Sequence[Sequence[str]]) -> list[Hop]:
    """The agent's moves in order, each marked ``backtrack`` when it re-enters a visited node."""
    flat = flatten_path(agent_path)
    visited = {flat[0]}
    hops = []
    for source, target in zip(flat, flat[1:]):
        hops.append(Hop(source, target, backtrack=target in visited))
        visited.add(target)
    return hops


def target_views(episode: EpisodeMap) -> list[str]:
    """The episode's goal viewpoints that have a position (are on the scan's navigation graph)."""
    return [vp for vp in episode.goal_viewpoints if vp in episode.positions]


def _floor_nodes(episode: EpisodeMap) -> list[str]:
    """Viewpoints on the floors the episode touches (by height), always including its own nodes
    (and the viewpoints that see the target object)."""
    own = set(episode.gt_path) | set(flatten_path(episode.agent_path)) | set(target_views(episode))
    heights = [episode.positions[vp][2] for vp in own]
    low, high = min(heights) - FLOOR_MARGIN_M, max(heights) + FLOOR_MARGIN_M
    return [vp for vp, pos in episode.positions.items() if low <= pos[2] <= high or vp in own]


def _shifted(
    a: tuple[float, float], b: tuple[float, float], offset: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Segment a-b moved ``offset`` metres to its right (seen from a towards b)."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    norm = math.hypot(dx, dy) or 1.0
    nx_, ny_ = dy / norm * offset, -dx / norm * offset
    return (a[0] + nx_, a[1] + ny_), (b[0] + nx_, b[1] + ny_)


def _metric_text(name: str, value: float) -> str:
    """Per-episode success flags read yes/no (harnesses store them as 0/1 or 0/100)."""
    if name in SUCCESS_LABELS:
        return f"{name} {'yes' if value > 0 else 'no'}"
    return f"{name} {value:.2f}"


def _title(episode: EpisodeMap) -> str:
    import textwrap

    lines = [f"{episode.scan}  ·  {episode.instr_id}"]
    if episode.metrics:
        lines.append("   ".join(_metric_text(k, v) for k, v in episode.metrics.items()))
    if episode.instruction:
        wrapped = textwrap.wrap(episode.instruction, INSTRUCTION_WRAP_CHARS)
        if len(wrapped) > INSTRUCTION_MAX_LINES:
            wrapped = wrapped[:INSTRUCTION_MAX_LINES]
            wrapped[-1] = wrapped[-1][: INSTRUCTION_WRAP_CHARS - 1] + "…"
        lines.extend(wrapped)
    return "\n".join(lines)


def draw_episode_map(episode: EpisodeMap, dpi: int = DEFAULT_DPI) -> "Figure":
    """The top-down picture of one episode as a matplotlib Figure (caller saves or closes it)."""
    plt = _pyplot()
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=FIGURE_SIZE_IN, dpi=dpi)
    nodes = _floor_nodes(episode)
    shown = set(nodes)
    xy = {vp: episode.positions[vp][:2] for vp in nodes}

    for a, b in episode.edges:
        if a in shown and b in shown:
            ax.plot([xy[a][0], xy[b][0]], [xy[a][1], xy[b][1]], color=COLOURS["graph"], lw=0.8, zorder=1)
    ax.scatter([xy[v][0] for v in nodes], [xy[v][1] for v in nodes], s=12, color=COLOURS["graph"], zorder=2)

    gt = [xy[vp] for vp in episode.gt_path]
    ax.plot([p[0] for p in gt], [p[1] for p in gt], color=COLOURS["ground_truth"], lw=6, alpha=0.45,
            solid_capstyle="round", zorder=3)

    hops = agent_hops(episode.agent_path)
    extent = max(max(p[0] for p in xy.values()) - min(p[0] for p in xy.values()),
                 max(p[1] for p in xy.values()) - min(p[1] for p in xy.values()), 1.0)
    for hop in hops:
        colour = COLOURS["backtrack"] if hop.backtrack else COLOURS["agent"]
        source, target = xy[hop.source], xy[hop.target]
        if hop.backtrack:  # shift sideways so a way back does not hide the way there
            source, target = _shifted(source, target, BACKTRACK_OFFSET_FRACTION * extent)
        ax.annotate(
            "", xy=target, xytext=source, zorder=5,
            arrowprops=dict(arrowstyle="-|>", color=colour, lw=1.8, mutation_scale=14,
                            linestyle="--" if hop.backtrack else "-", shrinkA=3, shrinkB=3),
        )

    # A split without ground truth (test) gives only the start: there is no goal to draw.
    has_goal = len(episode.gt_path) > 1
    views = target_views(episode)
    object_goal = bool(episode.goal_viewpoints)  # success = stop where the object is seen: no radius
    start, goal = xy[episode.gt_path[0]], xy[episode.gt_path[-1]]
    stop = xy[flatten_path(episode.agent_path)[-1]]
    ax.scatter(*start, marker="s", s=90, color=COLOURS["start"], zorder=6)
    if views:
        # hollow and above the goal star, so the ground-truth end (one of them) shows both marks
        ax.scatter([xy[v][0] for v in views], [xy[v][1] for v in views], marker="D", s=170, facecolors="none",
                   edgecolors=COLOURS["target_views"], linewidths=2.0, zorder=6.5)
    if has_goal:
        if not object_goal:
            ax.add_patch(plt.Circle(goal, SUCCESS_RADIUS_M, fill=False, ls=":", lw=1.2, color=COLOURS["goal"],
                                    zorder=4))
        ax.scatter(*goal, marker="*", s=260, color=COLOURS["goal"], edgecolors="black", linewidths=0.6, zorder=6)
    ax.scatter(*stop, marker="X", s=110, color=COLOURS["stop"], edgecolors="white", linewidths=0.8, zorder=7)

    legend = [
        Line2D([], [], color=COLOURS["graph"], lw=1, marker="o", ms=3, label="navigation graph"),
        Line2D([], [], color=COLOURS["ground_truth"], lw=6, alpha=0.45, label="ground truth"),
        Line2D([], [], color=COLOURS["agent"], lw=1.8, label="agent"),
        Line2D([], [], color=COLOURS["start"], marker="s", ls="", label="start"),
        Line2D([], [], color=COLOURS["goal"], marker="*", ms=12, ls="", markeredgecolor="black",
               label=f"goal ({SUCCESS_RADIUS_M:g} m circle)"),
        Line2D([], [], color=COLOURS["stop"], marker="X", ms=9, ls="", label="agent stop"),
    ]
    if object_goal:
        legend[4].set_label("ground-truth end")
        obj = f"object {episode.target_object}" if episode.target_object is not None else "the target object"
        count = f"{len(views)} viewpoint{'s' if len(views) != 1 else ''}"
        legend.insert(5, Line2D([], [], color=COLOURS["target_views"], marker="D", ms=7, ls="", markerfacecolor="none",
                                markeredgewidth=2.0, label=f"sees {obj} ({count})"))
    if not has_goal:
        legend = [h for h in legend if h.get_label() not in ("ground truth", f"goal ({SUCCESS_RADIUS_M:g} m circle)",
                                                             "ground-truth end")]
    backtracks = sum(h.backtrack for h in hops)
    if backtracks:  # only when present, so a red mark always means the agent went back
        legend.insert(3, Line2D([], [], color=COLOURS["backtrack"], lw=1.8, ls="--",
                                label=f"backtracking ({backtracks} hop{'s' if backtracks > 1 else ''})"))
    ax.legend(handles=legend, loc="best", fontsize=7, framealpha=0.85)

    radius = SUCCESS_RADIUS_M if has_goal and not object_goal else 0.0
    xs = [p[0] for p in xy.values()] + [goal[0] - radius, goal[0] + radius]
    ys = [p[1] for p in xy.values()] + [goal[1] - radius, goal[1] + radius]
    ax.set_xlim(min(xs) - MAP_MARGIN_M, max(xs) + MAP_MARGIN_M)
    ax.set_ylim(min(ys) - MAP_MARGIN_M, max(ys) + MAP_MARGIN_M)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(_title(episode), fontsize=8, loc="left")
    fig.tight_layout()
    return fig


def plot_episode_map(episode: EpisodeMap, out_path: str | Path, dpi: int = DEFAULT_DPI) -> Path:
    """Draw one episode and save it as PNG at ``out_path`` (parent folders are created)."""
    plt = _pyplot()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = draw_episode_map(episode, dpi=dpi)
    try:
        fig.savefig(out, format="png")
    finally:
        plt.close(fig)
    return out


def plot_metrics_bars(
    table: Mapping[str, Mapping[str, float]],
    out_path: str | Path,
    metrics: Sequence[str] = BAR_METRICS,
    title: str = "",
    dpi: int = DEFAULT_DPI,
) -> Path:
    """Grouped bar chart of ``table[agent][metric]`` and save it as PNG.

    Rates (OSR, SR, SPL, nDTW, ×100) and lengths/errors (TL, NE, metres) have different units, so
    they get two panels side by side; a metric missing from every agent is left out.
    """
    plt = _pyplot()
    if not table:
        raise ValueError("metrics table is empty: nothing to plot")
    agents = list(table)
    present = [m for m in metrics if any(m in table[a] for a in agents)]
    if not present:
        raise ValueError(f"none of the metrics {list(metrics)} is in the table (keys: {sorted(table[agents[0]])})")
    metre_metrics = [m for m in present if m in ("TL", "NE", "OE")]
    rate_metrics = [m for m in present if m not in metre_metrics]
    panels = [(rate_metrics, "rate (×100)"), (metre_metrics, "metres")]
    panels = [(ms, unit) for ms, unit in panels if ms]
    widths = [max(len(ms), 1) for ms, _ in panels]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.0 + 1.4 * sum(widths), 4.0), dpi=dpi,
                             gridspec_kw={"width_ratios": widths}, squeeze=False)
    cmap = plt.get_cmap("tab10")
    bar_width = 0.8 / len(agents)
    for ax, (ms, unit) in zip(axes[0], panels):
        for i, agent in enumerate(agents):
            values = [float(table[agent].get(m, math.nan)) for m in ms]
            offsets = [j + (i - (len(agents) - 1) / 2) * bar_width for j in range(len(ms))]
            bars = ax.bar(offsets, values, bar_width, label=agent, color=cmap(i % 10))
            ax.bar_label(bars, fmt="%.1f", fontsize=6, padding=1)
        ax.set_xticks(range(len(ms)), ms)
        ax.set_ylabel(unit)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, format="png")
    finally:
        plt.close(fig)
    return out


# --- results files of the built-in harness -> episode maps ----------------------------------------

EPISODE_METRIC_KEYS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("NE", ("nav_error", "NE")),
    ("SR", ("success", "sr", "SR")),
    ("OSR", ("oracle_success", "oracle_sr", "OSR")),
    ("SPL", ("spl", "SPL")),
    ("nDTW", ("nDTW", "ndtw")),
    ("RGS", ("rgs", "RGS")),
)
"""(label, accepted keys) of the per-episode metrics shown under an episode map's title."""


def _episode_metrics(record: Mapping[str, Any]) -> dict[str, float]:
    source = record.get("metrics") if isinstance(record.get("metrics"), Mapping) else record
    out = {}
    for label, keys in EPISODE_METRIC_KEYS:
        for key in keys:
            value = source.get(key)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                out[label] = float(value)
                break
            if isinstance(value, bool):
                out[label] = 100.0 if value else 0.0
                break
    return out


def read_results(results_path: str | Path) -> list[dict]:
    """Per-episode records of a results JSON-lines file (blank lines skipped; bad lines named)."""
    path = Path(results_path)
    if not path.is_file():
        raise FileNotFoundError(f"results file not found: {path}")
    records = []
    for number, line in enumerate(read_text_file(path, "results file").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{number}: not valid JSON: {exc}") from None
        if not isinstance(record, dict) or "instr_id" not in record:
            raise ValueError(f"{path}:{number}: expected an object with 'instr_id'")
        if "trajectory" not in record and "path" not in record:
            raise ValueError(f"{path}:{number}: episode {record['instr_id']} has no 'trajectory' (or 'path')")
        records.append(record)
    return records


def _annotation_index(data_dir: Path, split: str | None) -> dict[str, dict]:
    """path_id (as str) -> R2R annotation item, from one split or from every split of ``data_dir``."""
    from harness_adapters.builtin.episodes import available_splits, r2r_dir, split_file

    splits = [split] if split else available_splits(data_dir)
    if not splits:
        raise FileNotFoundError(f"no R2R annotation files (R2R_*.json) under {r2r_dir(data_dir)}")
    index: dict[str, dict] = {}
    for name in splits:
        path = split_file(data_dir, name)
        items = read_json_file(path, f"R2R {name} annotations")
        if not isinstance(items, list) or not all(isinstance(item, dict) and "path_id" in item for item in items):
            raise ValueError(f"{path}: expected a list of R2R annotation objects, each with a 'path_id'")
        for item in items:
            index.setdefault(str(item["path_id"]), item)
    return index


def episode_maps_from_results(
    results_path: str | Path,
    data_dir: str | Path,
    episodes: int | None = None,
    split: str | None = None,
    instr_ids: Sequence[str] | None = None,
    dataset: str | None = None,
) -> list[EpisodeMap]:
    """Episode maps for the records of a built-in-harness results file.

    R2R: the ground-truth path and instruction come from ``{data_dir}/r2r/R2R_{split}.json`` (all
    splits when ``split`` is None), positions and edges from ``{data_dir}/connectivity``, the metrics
    from the records. Other datasets (``dataset``, default the ``run.json``'s, else R2R): the episodes
    of ``split`` (default the ``run.json``'s, else every split) from the dataset's own loader, each
    trajectory checked and rescored with the dataset's rules (:mod:`.ground_truth`). Picks the records
    named in ``instr_ids``, else the first ``episodes`` records (all when None).
    """
    from harness_adapters.analysis.ground_truth import read_run_record, run_dataset
    from harness_adapters.builtin.connectivity import load_scan_graph
    from harness_adapters.datasets import DEFAULT_DATASET

    root = Path(data_dir)
    records = read_results(results_path)
    run = read_run_record(Path(results_path))
    ds = run_dataset(run, dataset, Path(results_path))
    if instr_ids is not None:
        by_id = {r["instr_id"]: r for r in records}
        unknown = [i for i in instr_ids if i not in by_id]
        if unknown:
            raise KeyError(f"episode {unknown[0]} is not in {results_path}")
        records = [by_id[i] for i in instr_ids]
    elif episodes is not None:
        records = records[:episodes]
    if ds.name != DEFAULT_DATASET:
        return _dataset_maps(Path(results_path), records, root, ds, split or run.get("split"))
    annotations = _annotation_index(root, split)
    graphs: dict[str, Any] = {}
    maps = []
    for record in records:
        instr_id = str(record["instr_id"])
        path_id, _, k = instr_id.rpartition("_")
        item = annotations.get(path_id)
        if item is None:
            raise KeyError(f"episode {instr_id}: path_id {path_id} is in no R2R annotation file under {root / 'r2r'}")
        scan = record.get("scan", item["scan"])
        if scan not in graphs:
            graphs[scan] = load_scan_graph(root, scan)
        graph = graphs[scan]
        positions = {vp: tuple(float(c) for c in graph.positions[i]) for vp, i in graph.index.items()}
        instructions = item.get("instructions", [])
        instruction = instructions[int(k)] if k.isdigit() and int(k) < len(instructions) else ""
        maps.append(EpisodeMap(
            instr_id=instr_id,
            scan=scan,
            positions=positions,
            edges=list(graph.graph.edges()),
            gt_path=list(item["path"]),
            agent_path=nested_path(record.get("trajectory") or record["path"]),
            instruction=instruction,
            metrics=_episode_metrics(record),
        ))
    return maps


def _scan_layout(graph: Any) -> tuple[dict[str, Position], list[tuple[str, str]]]:
    return ({vp: tuple(float(c) for c in graph.positions[i]) for vp, i in graph.index.items()},
            list(graph.graph.edges()))


def _dataset_maps(results: Path, records: list[dict], root: Path, dataset: Any, split: str | None
                  ) -> list[EpisodeMap]:
    """Episode maps of a non-R2R run: ground truth from ``dataset.load``, metrics from ``dataset.score``."""
    from harness_adapters.analysis.ground_truth import GroundTruth, submission_triples

    truth = GroundTruth(root, dataset)
    splits = [split] if split else truth.splits()
    if not splits:
        raise FileNotFoundError(f"no {dataset.name} annotation files under {root / dataset.data_subdir}")
    by_id: dict[str, dict] = {}
    for name in splits:
        for instr_id, item in truth.by_id(name).items():
            by_id.setdefault(instr_id, item)
    layouts: dict[str, tuple[dict[str, Position], list[tuple[str, str]]]] = {}
    maps = []
    for record in records:
        instr_id = str(record["instr_id"])
        item = by_id.get(instr_id)
        if item is None:
            raise KeyError(f"episode {instr_id} is in no {dataset.name} annotation file ({', '.join(splits)}) "
                           f"under {root / dataset.data_subdir}")
        scan = item["scan"]
        if record.get("scan", scan) != scan:
            raise ValueError(f"{results}: episode {instr_id}: scan {record['scan']!r} is not the episode's {scan}")
        trajectory = record.get("trajectory") or record["path"]
        nested = nested_path(trajectory)
        if dataset.grounding and "pred_obj_id" not in record:
            raise ValueError(f"{results}: episode {instr_id} has no 'pred_obj_id' (a {dataset.name} record names "
                             "its predicted object, null for none)")
        pred = record.get("pred_obj_id")
        metrics: dict[str, float] = {}
        if dataset.has_gt(item):
            scored = truth.score(item, {"instr_id": instr_id, "trajectory": nested, "pred_obj_id": pred,
                                        "submission": record.get("submission") or submission_triples(nested)},
                                 results)
            metrics = _episode_metrics(scored)
        if scan not in layouts:
            layouts[scan] = _scan_layout(truth.connectivity.graph(scan))
        positions, edges = layouts[scan]
        maps.append(EpisodeMap(
            instr_id=instr_id, scan=scan, positions=positions, edges=edges, gt_path=list(item["path"]),
            agent_path=nested, instruction=item.get("instruction", ""), metrics=metrics,
            goal_viewpoints=tuple(item.get("goal_viewpoints", ())), target_object=item.get("obj_id"),
            pred_obj_id=pred if isinstance(pred, str) else None,
        ))
    return maps


def plot_results(
    results_path: str | Path,
    data_dir: str | Path,
    output: str | Path,
    episodes: int | None = None,
    split: str | None = None,
    instr_ids: Sequence[str] | None = None,
    progress: bool = False,
    dataset: str | None = None,
) -> list[Path]:
    """Write ``{output}/{instr_id}.png`` for the chosen episodes of a results file; returns the paths.

    ``progress``: a progress bar over the maps (stderr, shown only when it is a terminal): one map
    takes about a second.
    """
    from tqdm.auto import tqdm

    out = Path(output)
    written = []
    maps = episode_maps_from_results(results_path, data_dir, episodes, split, instr_ids, dataset)
    for episode in tqdm(maps, desc="episode maps", unit="map", disable=None if progress else True):
        written.append(plot_episode_map(episode, out / f"{episode.instr_id}.png"))
    return written
