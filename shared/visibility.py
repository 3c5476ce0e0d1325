"""Which cells of an occupancy grid the robot sees: line of sight on the grid.

The mapper's navigation graph marks what it has explored with it, and the planner charges for
what it has not seen (``services.planner.rolling``). The rule: a ray from the origin to each cell
centre, sampled every half cell; samples within 0.75 cell of either end are not judged (the robot
may stand in an inflated cell, and an obstacle cell is itself seen); the cell is seen unless a
judged sample falls in a blocked cell.

The rays run in a compiled loop that leaves each ray at its first blocked sample (numba, its
signature given, so it is compiled when this module is imported: once per machine, loaded from
``__pycache__`` after, at a process's start rather than at its first scan). Vectorised in numpy the
same rule judged every sample of every ray, about 12 ms per 100 x 100 grid on E2; the loop takes
about 3 ms with the same samples (``numpy.arange`` values, passed in), the same arithmetic and
so the same mask, bit for bit. It lives here, not in ``shared.grid``, so that only the services
that cast rays load it (loading numba and a kernel takes about 1 s of CPU when a process starts).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from shared.grid import FloatArray, OccupancyGrid


def visible_cells(grid: OccupancyGrid, origin: tuple[float, float]) -> NDArray[np.bool_]:
    """(ny, nx) mask of the cells whose centre a ray from ``origin`` reaches unobstructed."""
    ny, nx = grid.shape
    blocked = grid.blocked.ravel().copy()  # writable: the compiled signature takes no read-only arrays
    if not blocked.any():
        return np.ones((ny, nx), dtype=bool)
    cols, rows = np.meshgrid(np.arange(nx), np.arange(ny))
    vectors = grid.cell_centers(np.column_stack([cols.ravel(), rows.ravel()])) - np.asarray(origin)
    distance = np.hypot(vectors[:, 0], vectors[:, 1])
    res = grid.resolution
    local = np.asarray(origin) - np.asarray(grid.origin_xy)
    samples = np.arange(0.75 * res, float(distance.max()), 0.5 * res)  # [m] from the origin, every ray's prefix
    seen = _cast_rays(blocked, nx, ny, vectors, distance, float(local[0]), float(local[1]), res, samples)
    return np.asarray(seen).reshape(ny, nx)


@numba.njit(
    "boolean[::1](boolean[::1], int64, int64, float64[:, ::1], float64[::1], float64, float64, float64, float64[::1])",
    cache=True,
    nogil=True,
)
def _cast_rays(
    blocked: NDArray[np.bool_],
    nx: int,
    ny: int,
    vectors: FloatArray,
    distance: FloatArray,
    local_x: float,
    local_y: float,
    res: float,
    samples: FloatArray,
) -> NDArray[np.bool_]:
    """Per cell k (flat, row-major): whether the ray along ``vectors[k]`` (length ``distance[k]``),
    from the origin at (``local_x``, ``local_y``) in grid coordinates [m], passes no blocked cell."""
    seen = np.ones(distance.size, dtype=np.bool_)
    for k in range(distance.size):
        judged_to = distance[k] - 0.75 * res  # [m] where the ray's judged part ends
        length = max(distance[k], 1e-9)
        for along in samples:
            if not along < judged_to:
                break
            fraction = along / length
            ix = min(max(math.floor((local_x + fraction * vectors[k, 0]) / res), 0), nx - 1)
            iy = min(max(math.floor((local_y + fraction * vectors[k, 1]) / res), 0), ny - 1)
            if blocked[iy * nx + ix]:
                seen[k] = False
                break
    return seen
