"""Grid A* (eqs. 7-10) against scipy's Dijkstra, BFS proxy against brute force, path post-processing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from services.mapper.grid import build_grid
from services.planner.astar import (
    astar,
    local_target,
    nearest_free,
    path_blocked,
    resample_and_smooth,
)
from shared.grid import OccupancyGrid
from shared.params import GridParams

P_THRESH = 0.45
W_OBS = 5.0
MOVES = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]


def random_grid(rng: np.random.Generator, ny: int = 14, nx: int = 19, density: float = 0.3) -> OccupancyGrid:
    prob = rng.uniform(0.0, 0.44, size=(ny, nx))
    hard = rng.random((ny, nx)) < density
    prob[hard] = rng.uniform(0.45, 1.0, size=int(hard.sum()))
    return OccupancyGrid((-1.3, 2.2), 0.25, prob.astype(np.float32), P_THRESH)


def reference_costs(grid: OccupancyGrid, start: tuple[int, int]) -> np.ndarray:
    """Eq. 8 costs from start to every cell by scipy's Dijkstra on the explicit 8-connected graph."""
    ny, nx = grid.shape
    free = grid.prob < P_THRESH
    rows, cols, weights = [], [], []
    for y in range(ny):
        for x in range(nx):
            if not free[y, x]:
                continue
            for dx, dy in MOVES:
                u, v = x + dx, y + dy
                if 0 <= u < nx and 0 <= v < ny and free[v, u]:
                    c_move = math.sqrt(2) if dx and dy else 1.0
                    rows.append(y * nx + x)
                    cols.append(v * nx + u)
                    weights.append(c_move * grid.resolution * (1 + W_OBS * float(grid.prob[v, u])))
    graph = coo_matrix((weights, (rows, cols)), shape=(nx * ny, nx * ny)).tocsr()
    return dijkstra(graph, directed=True, indices=start[1] * nx + start[0]).reshape(ny, nx)


def path_cost(grid: OccupancyGrid, path: list[tuple[int, int]]) -> float:
    """The eq. 8 cost of a cell path, summed over its moves as reference_costs weighs them."""
    total = 0.0
    for (x0, y0), (x1, y1) in zip(path, path[1:], strict=False):
        c_move = math.sqrt(2) if x0 != x1 and y0 != y1 else 1.0
        total += c_move * grid.resolution * (1 + W_OBS * float(grid.prob[y1, x1]))
    return total


def check_path(grid: OccupancyGrid, path: list[tuple[int, int]], start, goal) -> None:
    assert path[0] == start and path[-1] == goal
    for (x0, y0), (x1, y1) in zip(path, path[1:], strict=False):
        assert max(abs(x1 - x0), abs(y1 - y0)) == 1
    assert all(grid.prob[y, x] < P_THRESH for x, y in path)


def test_astar_cost_equals_scipy_dijkstra_on_random_grids() -> None:
    rng = np.random.default_rng(11)
    reachable = unreachable = 0
    for _ in range(40):
        grid = random_grid(rng, density=rng.uniform(0.1, 0.55))
        free_cells = np.argwhere(grid.prob < P_THRESH)
        sy, sx = free_cells[rng.integers(len(free_cells))]
        costs = reference_costs(grid, (int(sx), int(sy)))
        for gy, gx in free_cells[rng.choice(len(free_cells), size=6, replace=False)]:
            start, goal = (int(sx), int(sy)), (int(gx), int(gy))
            path = astar(grid, start, goal, W_OBS, P_THRESH)
            if np.isinf(costs[gy, gx]):
                assert path is None
                unreachable += 1
            else:
                assert path is not None
                check_path(grid, path, start, goal)
                assert path_cost(grid, path) == pytest.approx(costs[gy, gx], rel=1e-9)
                reachable += 1
    assert reachable > 50 and unreachable > 20  # both branches really exercised


def test_astar_is_deterministic_and_handles_trivial_cases() -> None:
    grid = OccupancyGrid((0.0, 0.0), 0.25, np.zeros((10, 10), np.float32), P_THRESH)
    first = astar(grid, (0, 0), (9, 5), W_OBS, P_THRESH)
    assert first == astar(grid, (0, 0), (9, 5), W_OBS, P_THRESH)
    assert first is not None and len(first) == 10  # 5 diagonal + 4 straight moves
    assert astar(grid, (3, 3), (3, 3), W_OBS, P_THRESH) == [(3, 3)]
    prob = np.zeros((10, 10), np.float32)
    prob[5, 5] = 1.0
    blocked = OccupancyGrid((0.0, 0.0), 0.25, prob, P_THRESH)
    assert astar(blocked, (5, 5), (0, 0), W_OBS, P_THRESH) is None
    assert astar(blocked, (0, 0), (5, 5), W_OBS, P_THRESH) is None
    with pytest.raises(ValueError, match="outside"):
        astar(grid, (0, 0), (10, 0), W_OBS, P_THRESH)
    with pytest.raises(ValueError, match="w_obs"):
        astar(grid, (0, 0), (1, 0), -1.0, P_THRESH)


def test_soft_cost_steers_around_high_probability_cells() -> None:
    prob = np.zeros((5, 9), np.float32)
    prob[1:4, 4] = 0.4  # soft band in the middle column, free above and below at rows 0 and 4
    grid = OccupancyGrid((0.0, 0.0), 1.0, prob, P_THRESH)
    through = astar(grid, (0, 2), (8, 2), 0.0, P_THRESH)
    around = astar(grid, (0, 2), (8, 2), 50.0, P_THRESH)
    assert through is not None and (4, 2) in through
    assert around is not None and ((4, 0) in around or (4, 4) in around)


def lexicographic_nearest(grid: OccupancyGrid, cell: tuple[int, int]) -> tuple[int, int] | None:
    free = np.argwhere(grid.prob < P_THRESH)  # rows of (iy, ix)
    if len(free) == 0:
        return None
    dy, dx = free[:, 0] - cell[1], free[:, 1] - cell[0]
    keys = np.lexsort((free[:, 1], free[:, 0], dx**2 + dy**2, np.maximum(abs(dx), abs(dy))))
    iy, ix = free[keys[0]]
    return int(ix), int(iy)


def test_nearest_free_equals_brute_force() -> None:
    rng = np.random.default_rng(12)
    for _ in range(30):
        grid = random_grid(rng, density=rng.uniform(0.5, 0.95))
        for iy, ix in np.argwhere(grid.prob >= P_THRESH)[:10]:
            cell = (int(ix), int(iy))
            assert nearest_free(grid, cell, P_THRESH) == lexicographic_nearest(grid, cell)
    grid = random_grid(rng)
    iy, ix = np.argwhere(grid.prob < P_THRESH)[0]
    assert nearest_free(grid, (int(ix), int(iy)), P_THRESH) == (int(ix), int(iy))
    full = OccupancyGrid((0.0, 0.0), 0.25, np.ones((4, 4), np.float32), P_THRESH)
    assert nearest_free(full, (1, 1), P_THRESH) is None


def test_local_target_inside_and_clipped() -> None:
    params = GridParams()
    grid = build_grid(np.zeros((0, 3)), (0.3, -0.4), params)
    ny, nx = grid.shape
    robot = (0.1, -0.2)
    assert local_target(grid, robot, (2.0, 3.0)) == (grid.world_to_cell((2.0, 3.0)), True)
    for angle in np.linspace(-math.pi, math.pi, 37):
        goal = (robot[0] + 30 * math.cos(angle), robot[1] + 30 * math.sin(angle))
        cell, inside = local_target(grid, robot, goal)
        assert not inside
        ix, iy = cell
        assert ix in (0, nx - 1) or iy in (0, ny - 1)  # the boundary cell the ray leaves by
        centre = np.array(grid.cell_to_world(cell))
        ray = np.array(goal) - robot
        offset = centre - robot
        assert offset @ ray > 0
        lateral = abs(ray[0] * offset[1] - ray[1] * offset[0]) / np.linalg.norm(ray)
        assert lateral <= grid.resolution / math.sqrt(2) + 1e-9
    with pytest.raises(ValueError, match="outside"):
        local_target(grid, (50.0, 0.0), (0.0, 0.0))


def test_resample_and_smooth() -> None:
    corner = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.3]])
    out = resample_and_smooth(corner, ds=0.2, width=5)
    np.testing.assert_array_equal(out[0], corner[0])
    np.testing.assert_array_equal(out[-1], corner[-1])
    raw = resample_and_smooth(corner, ds=0.2, width=1)  # no smoothing: the uniform resampling itself
    arc = np.arange(18) * 3.3 / 17  # 3.3 m of path in 17 equal steps <= 0.2 m
    on_path = np.where(arc[:, None] <= 2.0, np.column_stack([arc, 0 * arc]), np.column_stack([0 * arc + 2, arc - 2]))
    np.testing.assert_allclose(raw, on_path, atol=1e-12)
    # Interior points: the centred 5-sample mean of the resampled points.
    expected = np.array([raw[i - 2 : i + 3].mean(axis=0) for i in range(2, len(raw) - 2)])
    np.testing.assert_allclose(out[2:-2], expected, atol=1e-12)
    np.testing.assert_allclose(out[1], raw[0:3].mean(axis=0), atol=1e-12)
    line = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])  # duplicate points are tolerated
    np.testing.assert_allclose(resample_and_smooth(line)[:, 0], resample_and_smooth(line)[:, 1])
    assert resample_and_smooth(np.array([[1.0, 2.0]])).shape == (1, 2)
    with pytest.raises(ValueError, match="odd"):
        resample_and_smooth(corner, width=4)
    with pytest.raises(ValueError, match="ds"):
        resample_and_smooth(corner, ds=0.0)
    with pytest.raises(ValueError, match="shape"):
        resample_and_smooth(np.zeros((3, 3)))


def test_path_blocked() -> None:
    prob = np.zeros((20, 20), np.float32)
    prob[:, 10] = 1.0  # wall at x in [2.5, 2.75)
    prob[5, 2] = 1.0  # the robot's own inflated cell
    grid = OccupancyGrid((0.0, 0.0), 0.25, prob, P_THRESH)
    assert path_blocked(np.array([[1.0, 1.0], [4.0, 1.0]]), grid, P_THRESH)
    assert not path_blocked(np.array([[1.0, 1.0], [2.3, 4.0]]), grid, P_THRESH)
    assert not path_blocked(np.array([[0.6, 1.3], [1.0, 3.0]]), grid, P_THRESH)  # starts in a blocked cell
    assert path_blocked(np.array([[0.6, 1.3], [1.0, 3.0], [3.0, 3.0]]), grid, P_THRESH)
    assert not path_blocked(np.array([[20.0, 1.0], [30.0, 1.0]]), grid, P_THRESH)  # off the grid
