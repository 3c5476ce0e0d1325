"""Rolling-horizon planning decision (paper section III.C), run by the planner service at 1 Hz.

``plan_step`` is pure: the grid, the robot, the goal and the navigation graph's current route
go in, one smoothed world-frame path comes out. The choices, in order:

1. Goal on the grid: A* to the goal cell (a free proxy by BFS if it is blocked). If it is
   reached the path goes to the goal and the graph's waypoints are ignored: the graph never
   overrides a goal that the grid can reach (the authors' waypoints overrode it for good).
   A goal less than ``goal_margin_m`` outside the grid is treated like one on it, through the
   eq. 7 clip: a goal near the boundary otherwise leaves and re-enters the grid as the robot
   moves by a cell, and the path flipped every second between "round the fence to the goal"
   and "to the graph's frontier" (measured on e1_exploration: the robot dithered for 100 s).
2. Otherwise, if the graph offers a route: leading waypoints within ``waypoint_reached_m`` of
   the robot count as passed (it does not turn back to a node it stands near). A* then plans
   to the last waypoint of the run that is still on the grid (the eq. 7 clip towards the next
   one when that run is empty), falling back to earlier ones if it is unreachable. Intermediate
   nodes on the grid add nothing that A* does not see itself, and aiming at them made the robot
   flip between "go to the node behind me" and "go round the obstacle" in tests.
3. Otherwise, goal off the grid: A* to the eq. 7 target, the robot-to-goal ray clipped to the
   grid. It counts only if the target (after the BFS proxy) is farther than
   ``waypoint_reached_m`` from the robot: a target pressed against the far wall of a dead end
   is reachable but leads nowhere (the same rule holds for a goal within the margin).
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
``path_blocked`` and the service's early replanning cannot fire on its own output. The window
is narrowed too when the smoothed path comes closer to a hard cell than the raw one at its
tightest (clearance interpolated between cell centres): a path bending through a 1.0 m door
was smoothed 0.1 m towards the jamb, and the robot's corner hit it. Last, interior samples
closer than ``centre_clearance_m`` to a hard cell climb the clearance field by up to
``centre_max_shift_m`` (kept only if the result is not blocked): A* on 0.25 m cells cannot put
a path on a door's centre line, and the 0.70 m body, turning in the door 0.38 m from a jamb,
touched it (E2 e2_dead_end with theta_0).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import distance_transform_edt, map_coordinates

from services.planner.astar import astar, local_target, nearest_free, path_blocked, resample_and_smooth
from shared.footprint import Footprint
from shared.geometry import finite_rows
from shared.grid import OccupancyGrid, distance_from_occupancy
from shared.params import GridParams, PlannerParams
from shared.visibility import visible_cells

Source = Literal["goal", "graph", "none"]
CLEARANCE_SLACK_M = 0.02  # smoothing may take this much of the raw path's least clearance [m]
CENTRE_STEP_M = 0.02  # gradient step of the centring [m]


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


def _outside_distance(grid: OccupancyGrid, xy: tuple[float, float]) -> float:
    """Distance from ``xy`` to the grid's square [m] (0 inside)."""
    x_min, y_min, x_max, y_max = grid.bounds
    return math.hypot(max(x_min - xy[0], 0.0, xy[0] - x_max), max(y_min - xy[1], 0.0, xy[1] - y_max))


def _plan_to(
    grid: OccupancyGrid,
    robot: tuple[float, float],
    point: tuple[float, float],
    params: PlannerParams,
    p_thresh: float,
    clearance: NDArray[np.float64],
    extra_cost: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], tuple[float, float]] | None:
    """Smoothed A* path from the robot towards ``point`` (eq. 7 clipped if off the grid), and its end;
    ``clearance`` is the grid's ``_clearance_field``, ``extra_cost`` added to each cell's step cost."""
    target_cell, inside = local_target(grid, robot, point)
    goal_cell = nearest_free(grid, target_cell, p_thresh)
    start_cell = nearest_free(grid, grid.world_to_cell(robot), p_thresh)
    if goal_cell is None or start_cell is None:
        return None
    cells = astar(grid, start_cell, goal_cell, params.w_obs, p_thresh, extra_cost)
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
    keep = _clearance_along(clearance, grid, resample_and_smooth(raw, params.resample_m, 1)[1:-1]).min(initial=np.inf)
    for width in range(params.smooth_width, 0, -2):
        path = resample_and_smooth(raw, params.resample_m, width)
        kept = _clearance_along(clearance, grid, path[1:-1]).min(initial=np.inf) >= keep - CLEARANCE_SLACK_M
        if not path_blocked(path, grid, p_thresh) and kept:
            break
    centred = resample_and_smooth(_centre(path, clearance, grid, params), params.resample_m, 1)
    return (path if path_blocked(centred, grid, p_thresh) else centred), end


def _centre(
    path: NDArray[np.float64], field: NDArray[np.float64], grid: OccupancyGrid, params: PlannerParams
) -> NDArray[np.float64]:
    """Interior samples with less than ``centre_clearance_m`` moved up the clearance gradient, by
    at most ``centre_max_shift_m``: towards the middle of a door, away from a lone wall."""
    if len(path) < 3 or not np.isfinite(field).all():
        return path
    capped = np.minimum(field, params.centre_clearance_m + grid.resolution)
    grad_row, grad_col = np.gradient(capped)
    start = path[1:-1]
    points = start.copy()
    step = CENTRE_STEP_M
    for _ in range(math.ceil(params.centre_max_shift_m / step)):
        low = _clearance_along(capped, grid, points) < params.centre_clearance_m
        gradient = np.column_stack([_clearance_along(grad_col, grid, points), _clearance_along(grad_row, grid, points)])
        norm = np.hypot(gradient[:, 0], gradient[:, 1])
        move = low & (norm > 1e-9)
        if not move.any():
            break
        points[move] += step * gradient[move] / norm[move, None]
        shift = points - start
        length = np.hypot(shift[:, 0], shift[:, 1])
        over = length > params.centre_max_shift_m
        points[over] = start[over] + shift[over] * (params.centre_max_shift_m / length[over, None])
    return np.vstack([path[:1], points, path[-1:]])


def _clearance_field(grid: OccupancyGrid, p_thresh: float) -> NDArray[np.float64]:
    """Distance [m] from each cell centre to the nearest hard-obstacle cell centre (inf if none)."""
    hard = grid.prob >= p_thresh
    if not hard.any():
        return np.full(grid.shape, np.inf)
    return np.asarray(distance_transform_edt(~hard), dtype=float) * grid.resolution


def _clearance_along(
    field: NDArray[np.float64], grid: OccupancyGrid, points: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``field`` interpolated bilinearly between cell centres at the points (K, 2) [m]."""
    if len(points) == 0 or not np.isfinite(field).all():
        return np.full(len(points), np.inf)
    index = (points - np.asarray(grid.origin_xy)) / grid.resolution - 0.5  # (col, row) in cell-centre units
    return np.asarray(map_coordinates(field, [index[:, 1], index[:, 0]], order=1, mode="nearest"), dtype=float)


def plan_step(
    grid: OccupancyGrid,
    robot_xy: ArrayLike,
    goal_xy: ArrayLike,
    graph_route: list[tuple[float, float]] | None,
    params: PlannerParams,
    p_thresh: float,
    extra_cost: NDArray[np.float64] | None = None,
    previous: Source | None = None,
) -> PlanResult:
    """One rolling-horizon decision; see the module docstring for the order of the choices.

    ``extra_cost`` (ny, nx) is added to every cell's step cost (``cell_costs``). ``previous`` is
    the source of the last plan: while the goal is off the grid, that source is tried first and
    kept while it still gives a path (hysteresis: a goal just off the grid made the source switch
    175 times in 600 plans between goal, graph and none, and the robot dithered).
    """
    robot = _xy(robot_xy, "robot_xy")
    goal = _xy(goal_xy, "goal_xy")
    if params.smooth_width % 2 == 0:
        raise ValueError(f"planner.smooth_width must be odd, got {params.smooth_width}")
    if not grid.contains(robot):
        return PlanResult(None, None, "none", f"robot {robot} is outside the grid {grid.bounds}")
    reach = params.waypoint_reached_m
    clearance = _clearance_field(grid, p_thresh)  # one distance transform for every A* target below

    def to(point: tuple[float, float]) -> tuple[NDArray[np.float64], tuple[float, float]] | None:
        return _plan_to(grid, robot, point, params, p_thresh, clearance, extra_cost)

    goal_inside = grid.contains(goal)
    goal_near = goal_inside or _outside_distance(grid, goal) <= params.goal_margin_m
    notes = ["goal on the grid but unreachable" if goal_inside else "goal off the grid"]

    def by_goal() -> PlanResult | None:
        direct = to(goal)
        if direct is not None and (goal_inside or math.dist(direct[1], robot) > reach):
            if goal_inside:
                return PlanResult(direct[0], direct[1], "goal", "goal on the grid and reachable")
            if goal_near:
                return PlanResult(direct[0], direct[1], "goal", f"goal within {params.goal_margin_m} m of the grid")
            return PlanResult(direct[0], direct[1], "goal", "towards the goal through the grid boundary (eq. 7)")
        if not goal_inside:
            notes.append("eq. 7 target unreachable" if direct is None else "eq. 7 target gives no progress (dead end)")
        return None

    def by_graph() -> PlanResult | None:
        if not graph_route:
            notes.append("no graph route")
            return None
        waypoints = [_xy(w, "graph waypoint") for w in graph_route]
        while waypoints and math.dist(waypoints[0], robot) <= reach:
            del waypoints[0]  # passed
        on_grid = list(itertools.takewhile(grid.contains, waypoints))
        for waypoint in reversed(on_grid or waypoints[:1]):
            via = to(waypoint)
            if via is not None:
                return PlanResult(via[0], via[1], "graph", f"{notes[0]}; following the graph towards {waypoint}")
        notes.append("graph waypoints unreachable" if waypoints else f"every graph waypoint within {reach} m")
        return None

    goal_first = goal_inside or previous == "goal" or (goal_near and previous != "graph")
    order = [by_goal, by_graph] if goal_first else [by_graph, by_goal]
    for choice in order:
        result = choice()
        if result is not None:
            return result
    return PlanResult(None, None, "none", "; ".join(notes))


def cell_costs(
    grid: OccupancyGrid,
    robot_xy: ArrayLike,
    grid_params: GridParams,
    footprint: Footprint,
    params: PlannerParams,
) -> NDArray[np.float64]:
    """Per-cell step cost added to eq. 8's (ny, nx): the footprint's and the unseen space's.

    Footprint: a cell whose centre is within the inscribed core of a return is hard already (the
    grid's r_c); from there out to the circumscribed radius plus margin the cost falls linearly
    from ``footprint_w`` to 0, so a path keeps the room a turning body needs where it can, and
    takes a gap narrower than the circumscribed circle only when that is the way.
    Unseen: cells that a ray from the robot cannot reach past a hard cell cost ``unseen_w`` more:
    a wall the LiDAR has not seen yet is no shortcut (a route through such a wall made the robot
    turn round in a tight spot after a re-plan).
    """
    distance = distance_from_occupancy(grid.prob, grid_params)
    inner = footprint.inscribed_radius_m + footprint.margin_m
    outer = footprint.circumscribed_radius_m + footprint.margin_m
    graded = np.clip((outer - distance) / max(outer - inner, 1e-9), 0.0, 1.0)
    cost = params.footprint_w * graded
    if params.unseen_w > 0.0:
        cost = cost + params.unseen_w * ~visible_cells(grid, _xy(robot_xy, "robot_xy"))
    return np.asarray(cost, dtype=float)


def keep_route_costs(grid: OccupancyGrid, path: ArrayLike, params: PlannerParams) -> NDArray[np.float64]:
    """Per-cell step cost (ny, nx) of leaving the current route: ``keep_route_w`` on cells whose
    centre is farther than ``keep_route_m`` from the part of ``path`` (K, 2) on the grid.

    Route hysteresis: round a post, two routes often cost nearly the same, and which one A*
    found changed with every flicker of the grid; the robot turned from one side to the other
    and back until its time ran out (clutter-12 and clutter-22). A new route now wins only when
    it is cheaper by more than what its cells outside the old corridor add. Zero everywhere
    when ``keep_route_w`` is 0 or no point of the path is on the grid.
    """
    if params.keep_route_w <= 0.0:
        return np.zeros(grid.shape)
    points = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    on_route = np.zeros(grid.shape, dtype=bool)
    for point in finite_rows(points):
        if grid.contains(point):
            ix, iy = grid.world_to_cell(point)
            on_route[iy, ix] = True
    if not on_route.any():
        return np.zeros(grid.shape)
    away = np.asarray(distance_transform_edt(~on_route), dtype=float) * grid.resolution
    return np.where(away > params.keep_route_m, params.keep_route_w, 0.0)
