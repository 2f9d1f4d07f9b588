"""Angles of MatterSim's 36 discrete views, the one definition every module uses.

View ``i = 12 * row + step``: heading ``step * 30 deg`` (from world +y clockwise toward +x),
elevation ``(row - 1) * 30 deg`` (row 0 looks down, 1 is the horizon, 2 looks up); radians.
"""
from __future__ import annotations

from .constants import HORIZON_ROW, NUM_VIEWS, VIEW_STEP_RAD, VIEWS_PER_ROW


def view_heading(view_index: int) -> float:
    """Camera heading of discrete view ``view_index`` (``step * 30 deg``)."""
    return (view_index % VIEWS_PER_ROW) * VIEW_STEP_RAD


def view_elevation(view_index: int) -> float:
    """Camera elevation of discrete view ``view_index`` (row 0 = -30 deg, 1 = 0, 2 = +30 deg)."""
    return (view_index // VIEWS_PER_ROW - HORIZON_ROW) * VIEW_STEP_RAD


def view_angles(view_index: int) -> tuple[float, float]:
    """``(heading, elevation)`` of discrete view ``view_index``; outside ``[0, 36)`` is a ValueError."""
    if not 0 <= int(view_index) < NUM_VIEWS:
        raise ValueError(f"view_index must be in [0, {NUM_VIEWS}), got {view_index}")
    return view_heading(int(view_index)), view_elevation(int(view_index))
