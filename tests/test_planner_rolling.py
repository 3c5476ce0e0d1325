"""Rolling-horizon decision: goal first, the graph only where the grid leads nowhere."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mapper.grid import build_grid
from services.planner.astar import path_blocked
from services.planner.rolling import cell_costs, keep_route_costs, plan_step
from shared.footprint import Footprint
from shared.grid import OccupancyGrid
from shared.params import GridParams, PlannerParams
from shared.visibility import visible_cells

GRID = GridParams()
PLANNER = PlannerParams()
P = GRID.p_thresh
ROBOT = (0.1, -0.05)


def walls(*segments: tuple[float, float, float, float], spacing: float = 0.03) -> np.ndarray:
    """Dense returns along wall segments (x0, y0, x1, y1), z = 0.5 m."""
    points = []
    for x0, y0, x1, y1 in segments:
        n = max(2, math.ceil(math.hypot(x1 - x0, y1 - y0) / spacing))
        t = np.linspace(0.0, 1.0, n)
        points.append(np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0), np.full(n, 0.5)]))
    return np.vstack(points)


def box(cx: float, cy: float, half: float) -> list[tuple[float, float, float, float]]:
    a, b, c, d = (cx - half, cy - half), (cx + half, cy - half), (cx + half, cy + half), (cx - half, cy + half)
    return [(*a, *b), (*b, *c), (*c, *d), (*d, *a)]


def grid_of(points: np.ndarray, center: tuple[float, float] = ROBOT) -> OccupancyGrid:
    return build_grid(points, center, GRID)


def check_path(result, grid: OccupancyGrid, end: tuple[float, float] | None) -> None:
    assert result.path is not None
    np.testing.assert_allclose(result.path[0], ROBOT)
    if end is not None:
        np.testing.assert_allclose(result.path[-1], end)
    steps = np.linalg.norm(np.diff(result.path, axis=0), axis=1)
    assert np.all(steps <= PLANNER.resample_m + 1e-9)
    assert not path_blocked(result.path, grid, P)


def test_goal_on_the_grid_is_planned_to_directly() -> None:
    grid = grid_of(walls((2.0, -1.5, 2.0, 1.5)))
    goal = (3.5, 0.3)
    result = plan_step(grid, ROBOT, goal, [(-2.0, -2.0)], PLANNER, P)
    assert result.source == "goal" and result.target_xy == goal
    check_path(result, grid, goal)
    assert np.max(np.abs(result.path[:, 1])) > 1.5  # went around the wall


def test_distant_goal_gives_the_eq7_boundary_target() -> None:
    grid = grid_of(np.zeros((0, 3)))
    goal = (40.0, 12.0)
    result = plan_step(grid, ROBOT, goal, None, PLANNER, P)
    assert result.source == "goal"
    check_path(result, grid, result.target_xy)
    x_min, y_min, x_max, y_max = grid.bounds
    tx, ty = result.target_xy
    assert tx == pytest.approx(x_max - grid.resolution / 2)  # boundary cell centre, one cell inside
    ray = np.subtract(goal, ROBOT)
    lateral = abs(ray[0] * (ty - ROBOT[1]) - ray[1] * (tx - ROBOT[0])) / np.linalg.norm(ray)
    assert lateral <= grid.resolution


def test_graph_route_leads_when_the_goal_is_off_the_grid() -> None:
    grid = grid_of(walls(*box(-3.0, 3.0, 0.6)))
    goal = (40.0, 0.0)
    route = [(0.6, 0.3), (2.0, 1.5), (4.0, -2.0), (8.0, -3.0), (9.0, 4.0)]
    result = plan_step(grid, ROBOT, goal, route, PLANNER, P)
    assert result.source == "graph" and result.target_xy == (4.0, -2.0)  # last one before leaving the grid
    check_path(result, grid, (4.0, -2.0))
    off = plan_step(grid, ROBOT, goal, [(0.2, 0.1), (9.0, 4.0)], PLANNER, P)  # next waypoint off the grid
    assert off.source == "graph"
    assert off.target_xy[0] == pytest.approx(grid.bounds[2] - grid.resolution / 2)  # eq. 7 clip towards it
    boxed = plan_step(grid, ROBOT, goal, [(-3.0, 3.0)], PLANNER, P)  # waypoint enclosed: eq. 7 instead
    assert boxed.source == "goal" and "eq. 7" in boxed.reason


def test_dead_end_hands_over_to_the_graph() -> None:
    xs, ys = np.meshgrid(np.arange(1.0, 6.0, 0.1), np.arange(-6.0, 6.0, 0.1))  # a solid block ahead
    grid = grid_of(np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.5)]))
    goal = (30.0, 0.0)
    # Eq. 7 target lies in the block; its free proxy is right in front of the robot: no progress.
    alone = plan_step(grid, ROBOT, goal, None, PLANNER, P)
    assert alone.source == "none" and "dead end" in alone.reason
    route = [(0.4, 0.2), (-3.0, 3.0), (-8.0, 3.0), (30.0, 0.0)]
    result = plan_step(grid, ROBOT, goal, route, PLANNER, P)
    assert result.source == "graph" and result.target_xy == (-3.0, 3.0)  # (0.4, 0.2) counts as passed
    check_path(result, grid, (-3.0, 3.0))


def test_enclosed_robot_follows_graph_waypoints_it_can_reach() -> None:
    grid = grid_of(walls(*box(0.0, 0.0, 2.0)))
    goal = (20.0, 20.0)
    assert plan_step(grid, ROBOT, goal, None, PLANNER, P).source == "none"
    result = plan_step(grid, ROBOT, goal, [(1.2, 1.1), (9.0, 9.0)], PLANNER, P)
    assert result.source == "graph" and result.target_xy == (1.2, 1.1)
    check_path(result, grid, (1.2, 1.1))
    far = plan_step(grid, ROBOT, goal, [(9.0, 9.0)], PLANNER, P)  # clipped to the grid, outside the box
    assert far.source == "none" and far.path is None and "unreachable" in far.reason


def test_unreachable_goal_on_the_grid_uses_the_graph() -> None:
    grid = grid_of(walls(*box(3.0, 0.0, 0.8)))
    goal = (3.0, 0.0)  # inside a closed box
    assert plan_step(grid, ROBOT, goal, None, PLANNER, P).source == "none"
    result = plan_step(grid, ROBOT, goal, [(-2.5, 1.0)], PLANNER, P)
    assert result.source == "graph"
    check_path(result, grid, (-2.5, 1.0))


def test_robot_in_an_inflated_cell_still_plans() -> None:
    grid = grid_of(walls((0.25, -3.0, 0.25, 3.0)))  # wall 0.15 m from the robot
    ix, iy = grid.world_to_cell(ROBOT)
    assert grid.blocked[iy, ix]
    result = plan_step(grid, ROBOT, (-3.0, 1.0), None, PLANNER, P)
    assert result.source == "goal"
    np.testing.assert_allclose(result.path[0], ROBOT)
    np.testing.assert_allclose(result.path[-1], (-3.0, 1.0))


def test_reached_waypoints_and_robot_off_the_grid() -> None:
    grid = grid_of(walls(*box(0.0, 0.0, 2.0)))
    result = plan_step(grid, ROBOT, (20.0, 0.0), [(0.5, 0.5), (0.2, -0.6)], PLANNER, P)
    assert result.source == "none" and "within" in result.reason
    off = plan_step(grid, (30.0, 0.0), (40.0, 0.0), None, PLANNER, P)
    assert off.source == "none" and off.path is None
    with pytest.raises(ValueError, match="finite"):
        plan_step(grid, ROBOT, (math.inf, 0.0), None, PLANNER, P)


def test_goal_at_the_robot() -> None:
    grid = grid_of(np.zeros((0, 3)))
    result = plan_step(grid, ROBOT, ROBOT, None, PLANNER, P)
    assert result.source == "goal" and result.path is not None and len(result.path) == 1


def test_a_goal_just_off_the_grid_wins_over_a_graph_route_elsewhere() -> None:
    # The goal lies 0.5 m beyond the grid's east edge; the graph offers a frontier to the north-west.
    grid = grid_of(walls(*box(-3.0, 3.0, 0.3)))
    goal = (grid.bounds[2] + 0.5, 0.0)
    frontier = [(-4.5, 4.5)]
    near = plan_step(grid, ROBOT, goal, frontier, PLANNER, P)
    assert near.source == "goal" and near.path is not None
    assert near.path[-1][0] > grid.bounds[2] - 2 * grid.resolution  # ends on the east border
    far = plan_step(grid, ROBOT, goal, frontier, PLANNER.model_copy(update={"goal_margin_m": 0.0}), P)
    assert far.source == "graph"


def test_a_path_through_a_door_is_moved_onto_its_centre_line() -> None:
    # A wall at x = 2 with a 1.0 m door at y in [0.3, 1.3] (centre line y = 0.8); goal beyond it.
    door = walls((2.0, -4.0, 2.0, 0.3), (2.0, 1.3, 2.0, 4.0))
    grid = grid_of(door)
    goal = (4.0, 0.8)
    centred = plan_step(grid, ROBOT, goal, None, PLANNER, P)
    raw = plan_step(grid, ROBOT, goal, None, PLANNER.model_copy(update={"centre_max_shift_m": 0.0}), P)
    assert centred.path is not None and raw.path is not None

    def offset_in_door(path: np.ndarray) -> float:
        return float(abs(np.interp(2.0, path[:, 0], path[:, 1]) - 0.8))

    assert offset_in_door(centred.path) < 0.05
    assert offset_in_door(centred.path) < offset_in_door(raw.path)
    assert not path_blocked(centred.path, grid, P)


def test_the_previous_source_is_kept_while_the_goal_is_off_the_grid() -> None:
    # Same scene as above: with no history the near goal wins; after a graph plan the graph is kept
    # while it gives a path, and after an eq. 7 plan the goal is kept over the graph.
    grid = grid_of(walls(*box(-3.0, 3.0, 0.3)))
    near_goal = (grid.bounds[2] + 0.5, 0.0)
    frontier = [(-4.5, 4.5)]
    assert plan_step(grid, ROBOT, near_goal, frontier, PLANNER, P, previous="graph").source == "graph"
    assert plan_step(grid, ROBOT, near_goal, frontier, PLANNER, P, previous="goal").source == "goal"
    far_goal = (grid.bounds[2] + 5.0, 0.0)
    assert plan_step(grid, ROBOT, far_goal, frontier, PLANNER, P).source == "graph"
    assert plan_step(grid, ROBOT, far_goal, frontier, PLANNER, P, previous="goal").source == "goal"
    # A goal on the grid always wins, whatever came before.
    assert plan_step(grid, ROBOT, (3.0, 0.0), frontier, PLANNER, P, previous="graph").source == "goal"


def test_cell_costs_grade_the_footprint_and_charge_unseen_cells() -> None:
    footprint = Footprint()
    grid = grid_of(walls((2.0, -3.0, 2.0, 3.0)))  # a wall 1.9 m east of the robot
    costs = cell_costs(grid, ROBOT, GRID, footprint, PLANNER.model_copy(update={"unseen_w": 0.0}))
    centres = grid.cell_centers(np.argwhere(np.ones(grid.shape, dtype=bool))[:, ::-1])
    distance = np.abs(centres[:, 0] - 2.0).reshape(grid.shape)  # exact distance to the (dense) wall
    inner = footprint.inscribed_radius_m + footprint.margin_m
    outer = footprint.circumscribed_radius_m + footprint.margin_m
    row = grid.world_to_cell((0.0, 0.0))[1]
    for col in range(grid.shape[1]):
        d = distance[row, col]
        if d > inner + 0.01:  # outside the hard core
            expected = PLANNER.footprint_w * float(np.clip((outer - d) / (outer - inner), 0.0, 1.0))
            assert costs[row, col] == pytest.approx(expected, abs=0.05)
    unseen = cell_costs(grid, ROBOT, GRID, footprint, PLANNER.model_copy(update={"footprint_w": 0.0}))
    behind, front = grid.world_to_cell((3.5, 0.0)), grid.world_to_cell((1.0, 0.0))
    assert unseen[behind[1], behind[0]] == PLANNER.unseen_w and unseen[front[1], front[0]] == 0.0


def test_a_path_avoids_unseen_space_behind_a_wall_end() -> None:
    # A wall with a free end: the shortcut round its unseen far side costs more than the seen way.
    grid = grid_of(walls((1.0, -0.5, 1.0, 3.0)))
    goal = (2.0, 2.0)
    plain = plan_step(grid, ROBOT, goal, None, PLANNER, P)
    costs = cell_costs(grid, ROBOT, GRID, Footprint(), PLANNER)
    careful = plan_step(grid, ROBOT, goal, None, PLANNER, P, costs)
    assert plain.path is not None and careful.path is not None
    seen = visible_cells(grid, ROBOT)

    def unseen_share(path: np.ndarray) -> float:
        cells = [grid.world_to_cell((float(x), float(y))) for x, y in path]
        return float(np.mean([not seen[iy, ix] for ix, iy in cells]))

    assert unseen_share(careful.path) <= unseen_share(plain.path)


def test_keep_route_costs_charge_cells_outside_the_corridor_of_the_path() -> None:
    # Against brute force: a cell costs keep_route_w when its centre is farther than keep_route_m
    # from the centre of every cell the path's on-grid points fall in; path points off the grid
    # (or not finite) count for nothing.
    grid = grid_of(walls((2.0, -1.5, 2.0, 1.5)))
    path = np.array([[0.1, -0.05], [1.0, -1.0], [1.5, -2.0], [3.0, -2.2], [40.0, 0.0], [np.nan, 0.0]])
    params = PLANNER.model_copy(update={"keep_route_m": 0.47})  # no two cell centres are this far apart
    costs = keep_route_costs(grid, path, params)
    route = grid.cell_centers(np.array([grid.world_to_cell(p) for p in path[:4]]))
    centres = grid.cell_centers(np.argwhere(np.ones(grid.shape, dtype=bool))[:, ::-1])
    nearest = np.min(np.hypot(*(centres[:, None, :] - route[None, :, :]).transpose(2, 0, 1)), axis=1)
    expected = np.where(nearest > params.keep_route_m, params.keep_route_w, 0.0).reshape(grid.shape)
    np.testing.assert_array_equal(costs, expected)
    assert not keep_route_costs(grid, [[40.0, 0.0]], PLANNER).any()
    assert not keep_route_costs(grid, path, PLANNER.model_copy(update={"keep_route_w": 0.0})).any()


def test_a_route_round_the_other_side_of_a_post_is_kept_until_clearly_better() -> None:
    # A post between the robot and the goal, the goal a little north of the line: A* alone goes
    # round the north side. While the current path goes round the south, the plan keeps to the
    # south; a current path far off any sensible route does not hold the plan.
    grid = grid_of(walls(*box(1.6, 0.0, 0.3)))
    goal = (3.2, 0.25)
    costs = cell_costs(grid, ROBOT, GRID, Footprint(), PLANNER)
    fresh = plan_step(grid, ROBOT, goal, None, PLANNER, P, costs)
    assert fresh.path is not None and np.min(fresh.path[:, 1]) > -0.2  # north of the post
    south = np.array([[0.1, -0.05], [0.8, -0.7], [1.6, -0.95], [2.4, -0.7], [3.2, 0.25]])
    kept = plan_step(grid, ROBOT, goal, None, PLANNER, P, costs + keep_route_costs(grid, south, PLANNER))
    assert kept.path is not None and np.max(kept.path[(kept.path[:, 0] > 1.3) & (kept.path[:, 0] < 1.9), 1]) < -0.3
    detour = np.array([[0.1, -0.05], [0.1, -3.0], [3.2, -3.0], [3.2, 0.25]])
    free = plan_step(grid, ROBOT, goal, None, PLANNER, P, costs + keep_route_costs(grid, detour, PLANNER))
    assert free.path is not None and np.min(free.path[:, 1]) > -0.2
