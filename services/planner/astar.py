"""Grid A* of the rolling-horizon planner (paper section III.C, eqs. 7-10).

* ``local_target``: eq. 7, the goal cell if the goal is on the grid, else the robot-to-goal ray
  clipped parametrically to the grid (to the line of the outermost cell centres, so the target
  cell is the boundary cell the ray leaves by).
* ``nearest_free``: breadth-first search for a free proxy when a target (or the robot's own
  cell) is a hard obstacle.
* ``astar``: 8-connected A* with the step cost of eq. 8, ``c_move * Delta * (1 + w_obs * P(n'))``
  (c_move = 1 or sqrt 2), the Euclidean heuristic of eq. 9 (admissible and consistent, since
  every step costs at least its length), hard obstacles at P >= P_thresh (eq. 10), a binary heap
  as the open set and a deterministic tie-break (lower f, then lower h, then lower cell index).
* ``resample_and_smooth``: uniform arc-length resampling, then a moving average whose window
  shrinks near the ends, so the endpoints stay where they are.
* ``path_blocked``: whether a planned path now runs through a hard obstacle (replan early).

Cells are (ix, iy) tuples, as in ``services.mapper.grid``.
"""

from __future__ import annotations

import heapq
import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from shared.grid import Cell, OccupancyGrid

_SQRT2 = math.sqrt(2.0)
_MOVES: tuple[tuple[int, int, float], ...] = (
    (1, 0, 1.0),
    (-1, 0, 1.0),
    (0, 1, 1.0),
    (0, -1, 1.0),
    (1, 1, _SQRT2),
    (1, -1, _SQRT2),
    (-1, 1, _SQRT2),
    (-1, -1, _SQRT2),
)


def _check_cell(grid: OccupancyGrid, cell: Cell, name: str) -> tuple[int, int]:
    try:
        ix, iy = (int(cell[0]), int(cell[1]))
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"{name} must be a cell (ix, iy), got {cell!r}") from None
    if not grid.in_bounds((ix, iy)):
        ny, nx = grid.shape
        raise ValueError(f"{name} {cell!r} is outside the {nx}x{ny} grid")
    return ix, iy


def _check_thresh(p_thresh: float) -> None:
    if not (math.isfinite(p_thresh) and 0.0 < p_thresh <= 1.0):
        raise ValueError(f"p_thresh must lie in (0, 1], got {p_thresh!r}")


def step_cost(resolution: float, w_obs: float, p_next: float, diagonal: bool) -> float:
    """Eq. 8: the cost of one move into a cell of occupancy ``p_next``."""
    return (_SQRT2 if diagonal else 1.0) * resolution * (1.0 + w_obs * p_next)


def local_target(grid: OccupancyGrid, robot_xy: ArrayLike, goal_xy: ArrayLike) -> tuple[Cell, bool]:
    """Eq. 7: (target cell, whether the goal itself is on the grid). The robot must be on the grid."""
    if not grid.contains(robot_xy):
        raise ValueError(f"robot {robot_xy!r} is outside the grid {grid.bounds}")
    if grid.contains(goal_xy):
        return grid.world_to_cell(goal_xy), True
    robot = np.asarray(robot_xy, dtype=float)
    direction = np.asarray(goal_xy, dtype=float) - robot
    if not np.all(np.isfinite(direction)):
        raise ValueError(f"goal_xy must be two finite numbers, got {goal_xy!r}")
    half = 0.5 * grid.resolution
    x_min, y_min, x_max, y_max = grid.bounds
    low = np.array([x_min + half, y_min + half])
    high = np.array([x_max - half, y_max - half])
    t_exit = math.inf
    for axis in (0, 1):
        if direction[axis] != 0.0:
            bound = high[axis] if direction[axis] > 0.0 else low[axis]
            t_exit = min(t_exit, (bound - robot[axis]) / direction[axis])
    point = robot + max(t_exit, 0.0) * direction
    ix, iy = grid.world_to_cell(point)
    ny, nx = grid.shape
    return (min(max(ix, 0), nx - 1), min(max(iy, 0), ny - 1)), False


def nearest_free(grid: OccupancyGrid, cell: Cell, p_thresh: float) -> Cell | None:
    """The free cell nearest to ``cell`` (itself if free); None when the whole grid is blocked.

    Breadth-first search over 8-neighbours, so the result is at the smallest Chebyshev distance;
    among the free cells of that ring the Euclidean-closest wins, then the lowest (iy, ix).
    """
    _check_thresh(p_thresh)
    ix, iy = _check_cell(grid, cell, "cell")
    blocked = grid.prob >= p_thresh
    if not blocked[iy, ix]:
        return ix, iy
    ny, nx = grid.shape
    seen = np.zeros((ny, nx), dtype=bool)
    seen[iy, ix] = True
    queue: deque[tuple[int, int, int]] = deque([(ix, iy, 0)])
    found: list[tuple[int, int, int, int]] = []  # (d^2, iy, ix, depth)
    while queue:
        x, y, depth = queue.popleft()
        if found and depth > found[0][3]:
            break
        if not blocked[y, x]:
            found.append(((x - ix) ** 2 + (y - iy) ** 2, y, x, depth))
            continue
        for dx, dy, _ in _MOVES:
            u, v = x + dx, y + dy
            if 0 <= u < nx and 0 <= v < ny and not seen[v, u]:
                seen[v, u] = True
                queue.append((u, v, depth + 1))
    if not found:
        return None
    _, y, x, _ = min(found)
    return x, y


def astar(
    grid: OccupancyGrid,
    start: Cell,
    goal: Cell,
    w_obs: float,
    p_thresh: float,
    extra_cost: NDArray[np.float64] | None = None,
) -> list[Cell] | None:
    """The cheapest 8-connected cell path from start to goal (both included), or None.

    ``extra_cost`` (ny, nx) >= 0, if given, is added to eq. 8's ``w_obs * P`` of the cell entered
    (the planner's footprint and unseen-space costs); the heuristic stays admissible.

    None when start or goal is a hard obstacle (use ``nearest_free`` first) or the goal is not
    reachable; reachability is checked first with a connected-component labelling, so an
    unreachable goal costs no search.
    """
    _check_thresh(p_thresh)
    if not (math.isfinite(w_obs) and w_obs >= 0.0):
        raise ValueError(f"w_obs must be a finite number >= 0, got {w_obs!r}")
    sx, sy = _check_cell(grid, start, "start")
    gx, gy = _check_cell(grid, goal, "goal")
    free = grid.prob < p_thresh
    if not (free[sy, sx] and free[gy, gx]):
        return None
    if (sx, sy) == (gx, gy):
        return [(sx, sy)]
    labels, _ = ndimage.label(free, structure=np.ones((3, 3), dtype=int))
    if labels[sy, sx] != labels[gy, gx]:
        return None

    # Flat indices on a grid padded by one blocked cell, so moves need no bounds checks.
    ny, nx = grid.shape
    width = nx + 2
    res = grid.resolution
    padded_free = np.zeros((ny + 2, width), dtype=bool)
    padded_free[1:-1, 1:-1] = free
    prob = np.zeros((ny + 2, width))
    prob[1:-1, 1:-1] = grid.prob
    penalty = w_obs * prob
    if extra_cost is not None:
        extra = np.asarray(extra_cost, dtype=float)
        if extra.shape != grid.shape or not (np.all(np.isfinite(extra)) and np.all(extra >= 0.0)):
            raise ValueError(f"extra_cost must be finite, >= 0 and of the grid's shape {grid.shape}")
        penalty[1:-1, 1:-1] += extra
    enter = (res * (1.0 + penalty)).ravel().tolist()  # cardinal cost of entering a cell
    rows, cols = np.mgrid[0 : ny + 2, 0:width]
    heuristic = (res * np.hypot(cols - (gx + 1), rows - (gy + 1))).ravel().tolist()
    open_ok = padded_free.ravel().tolist()
    offsets = [(dy * width + dx, c) for dx, dy, c in _MOVES]
    start_i = (sy + 1) * width + sx + 1
    goal_i = (gy + 1) * width + gx + 1

    g = [math.inf] * len(enter)
    parent = [-1] * len(enter)
    g[start_i] = 0.0
    heap = [(heuristic[start_i], heuristic[start_i], start_i)]
    while heap:
        _, _, current = heapq.heappop(heap)
        if current == goal_i:
            break
        if not open_ok[current]:
            continue  # already expanded (lazy deletion)
        open_ok[current] = False
        g_current = g[current]
        for offset, c_move in offsets:
            n = current + offset
            if open_ok[n]:
                g_new = g_current + c_move * enter[n]
                if g_new < g[n]:
                    g[n] = g_new
                    parent[n] = current
                    h = heuristic[n]
                    heapq.heappush(heap, (g_new + h, h, n))
    path: list[Cell] = []
    node = goal_i
    while node != -1:
        row, col = divmod(node, width)
        path.append((col - 1, row - 1))
        node = parent[node]
    path.reverse()
    return path


def _resample(points: NDArray[np.float64], ds: float) -> NDArray[np.float64]:
    """Points at uniform arc-length spacing <= ds along the polyline, endpoints kept."""
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.any(np.diff(points, axis=0) != 0.0, axis=1)
    points = points[keep]
    if len(points) < 2:
        return points.copy()
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    n = max(1, math.ceil(s[-1] / ds - 1e-9))
    samples = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(samples, s, points[:, 0]), np.interp(samples, s, points[:, 1])])


def _as_path(points: ArrayLike) -> NDArray[np.float64]:
    path = np.asarray(points, dtype=float)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0:
        raise ValueError(f"path must have shape (K, 2) with K >= 1, got {path.shape}")
    if not np.all(np.isfinite(path)):
        raise ValueError("path contains NaN or inf")
    return path


def resample_and_smooth(points: ArrayLike, ds: float = 0.2, width: int = 5) -> NDArray[np.float64]:
    """Resample a (K, 2) path every ``ds`` metres of arc length, then smooth with a moving average.

    The window is ``width`` samples (odd), centred, and shrinks symmetrically near the ends
    (half-width min(w//2, i, n-1-i)), so the first and last points are left unchanged.
    """
    if not (math.isfinite(ds) and ds > 0.0):
        raise ValueError(f"ds must be a positive length in metres, got {ds!r}")
    if width < 1 or width % 2 == 0:
        raise ValueError(f"width must be a positive odd number of samples, got {width!r}")
    samples = _resample(_as_path(points), ds)
    n = len(samples)
    index = np.arange(n)
    half = np.minimum(np.minimum(index, n - 1 - index), width // 2)
    cumulative = np.vstack([np.zeros((1, 2)), np.cumsum(samples, axis=0)])
    window_sum = cumulative[index + half + 1] - cumulative[index - half]
    smoothed = window_sum / (2 * half + 1)[:, None]
    smoothed[0], smoothed[-1] = samples[0], samples[-1]  # exact, free of cumulative-sum rounding
    return smoothed


def path_blocked(path: ArrayLike, grid: OccupancyGrid, p_thresh: float) -> bool:
    """Whether the path (K, 2) crosses a hard obstacle on this grid (checked every quarter cell).

    Parts off the grid are not judged. A blocked stretch at the very start of the path is not
    counted: the robot may stand in an inflated cell, and the planner starts such paths from a
    free proxy cell anyway.
    """
    _check_thresh(p_thresh)
    samples = _resample(_as_path(path), 0.25 * grid.resolution)
    cells = np.floor((samples - np.asarray(grid.origin_xy)) / grid.resolution).astype(np.intp)
    ny, nx = grid.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < nx) & (cells[:, 1] >= 0) & (cells[:, 1] < ny)
    hit = np.zeros(len(cells), dtype=bool)
    hit[inside] = grid.prob[cells[inside, 1], cells[inside, 0]] >= p_thresh
    first_clear = int(np.argmin(hit)) if not hit.all() else len(hit)
    return bool(hit[first_clear:].any())
