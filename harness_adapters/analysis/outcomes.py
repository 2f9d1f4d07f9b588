"""Where closed-loop episodes go wrong (``tagavlm outcomes``).

A success rate says how many episodes ended within 3 m of the goal, not why the others did not.
This reads a built-in-harness results file next to the ground truth and counts, over all episodes,
how far the agent followed the ground-truth path (the first move, the leading moves that match)
and how it stopped (before moving, with fewer moves than the ground truth); over the failures, how
many passed within the success radius (oracle success). On a synthetic world, whose floor plans say
which room each viewpoint is in, it also counts the episodes that entered the goal's room, how many
of those stopped in it (reaching the room and recognising it are different skills), and the failures
that entered or ended in it. On REVERIE (success: stopping where the target object is visible) it
adds the grounding rows: episodes that named the target (RGS), that named no object, and the
successes that named a wrong object or none (reaching the object and recognising it are different
skills too). The dataset is the run's (``run.json``; absent: R2R) or ``dataset``; on R4R and REVERIE
the trajectories are checked and rescored with the dataset's rules. Comparing two results files (an
agent and the ``random`` baseline) shows whether a model navigates or is lucky.

    tagavlm outcomes --results runs/demo/runs/tagavlm/results.jsonl --data-dir .cache/demo/world/FINGERPRINT

or :func:`episode_outcomes` from Python.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

ROWS: tuple[tuple[str, str, str], ...] = (
    # (field, label, denominator)
    ("success", "success", "episodes"),
    ("first_move_right", "first move on the ground truth", "episodes"),
    ("gt_moves_followed", "ground-truth moves followed before the first deviation", "gt_moves"),
    ("stopped_without_moving", "stopped without moving", "episodes"),
    ("stopped_short", "stopped after fewer moves than the ground truth", "episodes"),
    ("backtracked", "backtracked at least once", "episodes"),
    ("entered_goal_room", "entered the goal's room", "episodes"),
    ("stopped_in_entered_goal_room", "stopped in the goal's room", "entered_goal_room"),
    ("failed_oracle_success", "failures that passed within the success radius", "failures"),
    ("failed_entered_goal_room", "failures that entered the goal's room", "failures"),
    ("failed_ended_in_goal_room", "failures that stopped in the goal's room", "failures"),
)
"""The rows of :func:`markdown`: counted field, label, what it is a share of."""
GROUNDING_ROWS: tuple[tuple[str, str, str], ...] = (
    ("grounded", "named the target object (RGS)", "episodes"),
    ("no_object", "named no object", "episodes"),
    ("success_not_grounded", "successes that named another object or none", "success"),
)
"""The rows added on a grounding dataset (REVERIE); in ``to_json`` only when counted."""
ALL_ROWS = ROWS + GROUNDING_ROWS
OBJECT_GOAL_LABELS = {"failed_oracle_success": "failures that passed a viewpoint that sees the target"}
"""Labels of :data:`ROWS` read differently when the goal is an object (REVERIE's oracle success is
passing a viewpoint from which the target is visible, not coming within a radius)."""

DENOMINATOR_LABELS = {"gt_moves": "gt moves", "entered_goal_room": "episodes that entered it",
                      "success": "successes"}
"""How :func:`markdown` names a denominator (others: the field name)."""


@dataclass
class OutcomeReport:
    """Counts over the episodes of one results file (rates: divide by the named denominator)."""

    results: str
    episodes: int = 0
    failures: int = 0
    gt_moves: int = 0
    success: int = 0
    first_move_right: int = 0
    gt_moves_followed: int = 0
    stopped_without_moving: int = 0
    stopped_short: int = 0
    backtracked: int = 0
    failed_oracle_success: int = 0
    entered_goal_room: int | None = None
    """Episodes whose trajectory reached a viewpoint of the goal's room; None when the data has no
    floor plans (real R2R), like every room count."""
    stopped_in_entered_goal_room: int | None = None
    """Of ``entered_goal_room``, the episodes that ended in the goal's room."""
    failed_entered_goal_room: int | None = None
    failed_ended_in_goal_room: int | None = None
    grounded: int | None = None
    """Episodes whose predicted object is the target (REVERIE's RGS); None on datasets without
    grounding, like every grounding count."""
    no_object: int | None = None
    success_not_grounded: int | None = None

    def rate(self, name: str) -> float | None:
        """``name`` as a percentage of its denominator (None when not counted or nothing to divide by)."""
        for field_name, _, denominator in ALL_ROWS:
            if field_name == name:
                value, total = getattr(self, name), getattr(self, denominator)
                return None if value is None or not total else 100.0 * value / total
        raise KeyError(f"unknown outcome {name!r} (choose from {', '.join(r[0] for r in ALL_ROWS)})")

    def to_json(self) -> dict[str, Any]:
        rows = ALL_ROWS if self.grounded is not None else ROWS
        return {"results": self.results, "episodes": self.episodes, "failures": self.failures,
                "gt_moves": self.gt_moves,
                "counts": {name: getattr(self, name) for name, _, _ in rows},
                "rates": {name: self.rate(name) for name, _, _ in rows}}


def markdown(reports: Sequence[tuple[str, OutcomeReport]]) -> str:
    """One column per (name, report); rows a report did not count (rooms on real data) are left out."""
    if not reports:
        raise ValueError("markdown: no reports to show")
    rows = [r for r in ALL_ROWS if any(getattr(rep, r[0]) is not None for _, rep in reports)]
    if all(rep.grounded is not None for _, rep in reports):  # every column an object-goal dataset
        rows = [(name, OBJECT_GOAL_LABELS.get(name, label), of) for name, label, of in rows]
    lines = ["| outcome | of | " + " | ".join(name for name, _ in reports) + " |",
             "| --- | --- | " + " | ".join("---:" for _ in reports) + " |"]
    for field_name, label, denominator in rows:
        cells = []
        for _, rep in reports:
            value, rate = getattr(rep, field_name), rep.rate(field_name)
            cells.append("-" if value is None else f"{rate:.1f} ({value})" if rate is not None else f"- ({value})")
        of = DENOMINATOR_LABELS.get(denominator, denominator.replace("_", " "))
        lines.append(f"| {label} | {of} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _followed(agent: Sequence[str], gt: Sequence[str]) -> int:
    """Leading ground-truth moves the agent made in order, before its first deviation."""
    count = 0
    for k in range(1, min(len(agent), len(gt))):
        if agent[k] != gt[k]:
            break
        count += 1
    return count


def episode_outcomes(results_path: str | Path, data_dir: str | Path, split: str | None = None,
                     dataset: str | None = None) -> OutcomeReport:
    """Count the outcomes of every episode of ``results_path`` (see the module docstring).

    Ground truth and positions come from ``data_dir`` as for ``tagavlm plot`` (``dataset``: as
    there); room rows need a synthetic world (``world.json``), else they stay None; grounding rows
    need a grounding dataset (REVERIE).
    """
    from harness_adapters.analysis.decisions import room_lookup
    from harness_adapters.analysis.ground_truth import read_run_record, run_dataset
    from harness_adapters.analysis.plotting import agent_hops, episode_maps_from_results, flatten_path

    maps = episode_maps_from_results(results_path, data_dir, split=split, dataset=dataset)
    if not maps:
        raise ValueError(f"{results_path}: no episodes")
    grounding = run_dataset(read_run_record(Path(results_path)), dataset, Path(results_path)).grounding
    rooms = room_lookup(data_dir)
    report = OutcomeReport(results=str(results_path))
    if rooms is not None:
        report.entered_goal_room = report.stopped_in_entered_goal_room = 0
        report.failed_entered_goal_room = report.failed_ended_in_goal_room = 0
    if grounding:
        report.grounded = report.no_object = report.success_not_grounded = 0
    for episode in maps:
        if "SR" not in episode.metrics:
            raise ValueError(f"{results_path}: episode {episode.instr_id} has no success metric")
        agent = flatten_path(episode.agent_path)
        gt = episode.gt_path
        success = episode.metrics["SR"] > 0
        report.episodes += 1
        report.gt_moves += len(gt) - 1
        report.success += int(success)
        report.first_move_right += int(len(agent) > 1 and len(gt) > 1 and agent[1] == gt[1])
        report.gt_moves_followed += _followed(agent, gt)
        report.stopped_without_moving += int(len(agent) == 1)
        report.stopped_short += int(len(agent) < len(gt))
        report.backtracked += int(any(hop.backtrack for hop in agent_hops(episode.agent_path)))
        entered = ended = False
        if rooms is not None:
            try:
                goal_room = rooms[(episode.scan, gt[-1])]
                visited = [rooms[(episode.scan, vp)] for vp in agent]
            except KeyError as exc:
                raise KeyError(f"episode {episode.instr_id}: viewpoint {exc.args[0][1]} of {episode.scan} "
                               f"is not in {Path(data_dir) / 'world.json'}") from None
            entered, ended = goal_room in visited, visited[-1] == goal_room
            report.entered_goal_room += int(entered)
            report.stopped_in_entered_goal_room += int(ended)  # ending there implies having entered
        if grounding:
            if "RGS" not in episode.metrics:
                raise ValueError(f"{results_path}: episode {episode.instr_id} has no grounding metric")
            grounded = episode.metrics["RGS"] > 0
            report.grounded += int(grounded)
            report.no_object += int(episode.pred_obj_id is None)
            report.success_not_grounded += int(success and not grounded)
        if success:
            continue
        report.failures += 1
        report.failed_oracle_success += int(episode.metrics.get("OSR", 0.0) > 0)
        if rooms is not None:
            report.failed_entered_goal_room += int(entered)
            report.failed_ended_in_goal_room += int(ended)
    return report


__all__ = ["ALL_ROWS", "DENOMINATOR_LABELS", "GROUNDING_ROWS", "OBJECT_GOAL_LABELS", "OutcomeReport",
           "episode_outcomes", "markdown", "ROWS"]
