"""Rolling-horizon planning decision (paper section III.C), run by the planner service at 1 Hz.

``plan_step`` is pure: the grid, the robot, the goal and the navigation graph's current route
go in, one smoothed world-frame path comes out. The choices, in order:

1. Goal on the grid: A* to the goal cell (a free proxy by BFS if it is blocked). If it is
   reached the path goes to the goal and the graph's waypoints are ignored: the graph never
   overrides a goal that the grid can reach (the authors' waypoints overrode it for good).
2. Otherwise, if the graph offers a route: leading waypoints within ``waypoint_reached_m`` of
   the robot count as passed (it does not turn back to a node it stands near). A* then plans
   to the last waypoint of the run that is still on the grid (the eq. 7 clip towards the next
   one when that run is empty), falling back to earlier ones if it is unreachable. Intermediate
   nodes on the grid add nothing that A* does not see itself, and aiming at them made the robot
   flip between "go to the node behind me" and "go round the obstacle" in tests.
3. Otherwise, goal off the grid: A* to the eq. 7 target, the robot-to-goal ray clipped to the
   grid. It counts only if the target (after the BFS proxy) is farther than
   ``waypoint_reached_m`` from the robot: a target pressed against the far wall of a dead end
   is reachable but leads nowhere.
4. Nothing reachable: source "none", no path; the service holds the robot and asks again.

Why the graph comes before eq. 7 when the goal is off the grid: eq. 7 has no memory. In a dead
end deeper than the grid's half width the clipped target flips between "behind the far wall"
(unreachable, so the robot turns back) and "inside the dead end" (reachable, so it turns in
again) every few metres, and the robot never leaves. The graph's frontiers carry the memory of
what has been seen, so its route leads out. In the open, the graph's best frontier (cost to it
plus straight-line distance to the goal) lies next to the eq. 7 target anyway, and without a
graph route eq. 7 works alone.

Both ends are handled the same way: a blocked robot cell starts A* from the nearest free cell.
The path starts at the robot's exact position and, when the target is a point (the goal, a
waypoint) whose cell was not replaced by a proxy, ends exactly on it; it is then resampled every
``resample_m`` and smoothed over ``smooth_width`` samples. A moving average cuts corners, by up
to a cell where A* hugs an obstacle; if the smoothed path would enter a hard-obstacle cell the
window is narrowed (5, 3, then 1 = resampling only), so that a fresh plan does not trip
``path_blocked`` and the service's early replanning cannot fire on its own output.
"""

from __future__ import annotations

import itertools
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


def _clear(grid: OccupancyGrid, a: tuple[float, float], b: tuple[float, float], p_thresh: float) -> bool:
    cells, _ = grid.segment_cells(a, b)
    return not bool(np.any(grid.prob[cells[:, 1], cells[:, 0]] >= p_thresh))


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
    if grid.world_to_cell(robot) == cells[0] and _clear(grid, raw[0], raw[2], p_thresh):
        del raw[1]
    if len(raw) > 2 and grid.world_to_cell(end) == cells[-1] and _clear(grid, raw[-3], raw[-1], p_thresh):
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
    if goal_inside:
        direct = _plan_to(grid, robot, goal, params, p_thresh)
        if direct is not None:
            return PlanResult(direct[0], direct[1], "goal", "goal on the grid and reachable")
        notes = ["goal on the grid but unreachable"]
    else:
        notes = ["goal off the grid"]

    if graph_route:
        waypoints = [_xy(w, "graph waypoint") for w in graph_route]
        while waypoints and math.dist(waypoints[0], robot) <= reach:
            del waypoints[0]  # passed
        on_grid = list(itertools.takewhile(grid.contains, waypoints))
        for waypoint in reversed(on_grid or waypoints[:1]):
            via = _plan_to(grid, robot, waypoint, params, p_thresh)
            if via is not None:
                return PlanResult(via[0], via[1], "graph", f"{notes[0]}; following the graph towards {waypoint}")
        notes.append("graph waypoints unreachable" if waypoints else f"every graph waypoint within {reach} m")
    else:
        notes.append("no graph route")

    if not goal_inside:
        direct = _plan_to(grid, robot, goal, params, p_thresh)
        if direct is not None and math.dist(direct[1], robot) > reach:
            return PlanResult(direct[0], direct[1], "goal", "towards the goal through the grid boundary (eq. 7)")
        notes.append("eq. 7 target unreachable" if direct is None else "eq. 7 target gives no progress (dead end)")
    return PlanResult(None, None, "none", "; ".join(notes))
