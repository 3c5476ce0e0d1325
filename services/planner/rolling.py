"""Rolling-horizon planning decision (paper section III.C), run by the planner service at 1 Hz.

``plan_step`` is pure: the grid, the robot, the goal and the navigation graph's current route
go in, one smoothed world-frame path comes out. The choices, in order:

1. Goal on the grid: A* to the goal cell (a free proxy by BFS if it is blocked). If it is
   reached the path goes to the goal and any graph waypoints are ignored for this tick: the
   graph never overrides a goal that the grid can reach.
2. Goal off the grid: A* to the eq. 7 target, the robot-to-goal ray clipped to the grid. This
   counts as progress only if the target (after the BFS proxy) is more than
   ``waypoint_reached_m`` from the robot: a target pressed against the far wall of a dead end
   is reachable but leads nowhere.
3. Otherwise (goal unreachable, no progress), if the graph offers a route: A* to its first
   waypoint that is farther than ``waypoint_reached_m`` from the robot (the eq. 7 clip towards
   it when it lies off the grid). Earlier waypoints are taken as passed, so the robot does not
   turn back to a node it stands near.
4. Nothing reachable: source "none", no path; the service keeps the robot still and asks again.

Both ends are handled the same way: a blocked robot cell starts A* from the nearest free cell.
The path starts at the robot's exact position and, when the target is a point (the goal, a
waypoint) whose cell was not replaced by a proxy, ends exactly on it; it is then resampled every
``resample_m`` and smoothed over ``smooth_width`` samples. A moving average cuts corners, by up
to a cell where A* hugs an obstacle; if the smoothed path would enter a hard-obstacle cell the
window is narrowed (5, 3, then 1 = resampling only), so that a fresh plan never trips
``path_blocked`` and the service's early replanning cannot fire on its own output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.mapper.grid import OccupancyGrid
from services.planner.astar import astar, local_target, nearest_free, path_blocked, resample_and_smooth
from shared.params import PlannerParams

Source = Literal["goal", "graph", "none"]


@dataclass(frozen=True)
class PlanResult:
    path: NDArray[np.float64] | None  # (K, 2) world frame [m], None when source == "none"
    target_xy: tuple[float, float] | None  # the point A* planned to [m]
    source: Source
    reason: str


def _xy(value: ArrayLike, name: str) -> tuple[float, float]:
    xy = np.asarray(value, dtype=float)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise ValueError(f"{name} must be two finite numbers (x, y), got {value!r}")
    return float(xy[0]), float(xy[1])


def _clear(grid: OccupancyGrid, a: tuple[float, float], b: tuple[float, float]) -> bool:
    cells, _ = grid.segment_cells(a, b)
    return not bool(np.any(grid.blocked[cells[:, 1], cells[:, 0]]))


def _plan_to(
    grid: OccupancyGrid,
    robot: tuple[float, float],
    point: tuple[float, float],
    params: PlannerParams,
    p_thresh: float,
) -> tuple[NDArray[np.float64], tuple[float, float]] | None:
    """Smoothed A* path from the robot towards ``point`` (eq. 7 clipped if off the grid), and its end."""
    target_cell, inside = local_target(grid, robot, point)
    goal_cell = nearest_free(grid, target_cell, p_thresh)
    start_cell = nearest_free(grid, grid.world_to_cell(robot), p_thresh)
    if goal_cell is None or start_cell is None:
        return None
    cells = astar(grid, start_cell, goal_cell, params.w_obs, p_thresh)
    if cells is None:
        return None
    end = point if inside and goal_cell == target_cell else grid.cell_to_world(goal_cell)
    # Robot -> start centre -> ... -> goal centre -> end touches no hard obstacle: every segment
    # lies in one cell or joins neighbouring free centres. The start (end) centre is left out
    # where the robot (end) shares its cell and the shortcut past it is clear too.
    raw = [robot, *(grid.cell_to_world(cell) for cell in cells), end]
    if grid.world_to_cell(robot) == cells[0] and _clear(grid, raw[0], raw[2]):
        del raw[1]
    if len(raw) > 2 and grid.world_to_cell(end) == cells[-1] and _clear(grid, raw[-3], raw[-1]):
        del raw[-2]
    for width in range(params.smooth_width, 0, -2):
        path = resample_and_smooth(raw, params.resample_m, width)
        if not path_blocked(path, grid, p_thresh):
            break
    return path, end


def plan_step(
    grid: OccupancyGrid,
    robot_xy: ArrayLike,
    goal_xy: ArrayLike,
    graph_route: list[tuple[float, float]] | None,
    params: PlannerParams,
    p_thresh: float,
) -> PlanResult:
    """One rolling-horizon decision; see the module docstring for the order of the choices."""
    robot = _xy(robot_xy, "robot_xy")
    goal = _xy(goal_xy, "goal_xy")
    if params.smooth_width % 2 == 0:
        raise ValueError(f"planner.smooth_width must be odd, got {params.smooth_width}")
    if not grid.contains(robot):
        return PlanResult(None, None, "none", f"robot {robot} is outside the grid {grid.bounds}")
    reach = params.waypoint_reached_m

    goal_inside = grid.contains(goal)
    direct = _plan_to(grid, robot, goal, params, p_thresh)
    if direct is not None:
        path, end = direct
        if goal_inside:
            return PlanResult(path, end, "goal", "goal on the grid and reachable")
        if math.dist(end, robot) > reach:
            return PlanResult(path, end, "goal", "towards the goal through the grid boundary (eq. 7)")
        why = "the eq. 7 target gives no progress (dead end)"
    else:
        why = "goal unreachable on the grid" if goal_inside else "eq. 7 target unreachable on the grid"

    if not graph_route:
        return PlanResult(None, None, "none", f"{why}; no graph route")
    waypoint = next((_xy(w, "graph waypoint") for w in graph_route if math.dist(w, robot) > reach), None)
    if waypoint is None:
        return PlanResult(None, None, "none", f"{why}; every graph waypoint is within {reach} m")
    via = _plan_to(grid, robot, waypoint, params, p_thresh)
    if via is None:
        return PlanResult(None, None, "none", f"{why}; graph waypoint {waypoint} unreachable too")
    path, end = via
    return PlanResult(path, end, "graph", f"{why}; following the graph towards {waypoint}")
