"""The occupancy grid the mapper publishes and the planner and mpc read (paper section III.B, eq. 6).

This module is the grid's contract: the grid type, what a cell's value means, and the cloud
filter every consumer of a scan applies. How the mapper builds a grid from scans (bridging
grazing walls, the short memory) is in ``services.mapper.grid``.

Cell values. Each cell holds an occupancy ``P(c)`` that is a function of the 2-D distance ``d``
from the cell centre to the nearest (filtered) LiDAR return. Change from the paper: eq. 6,
``P = 1 - Phi(d / sigma)``, is at most 0.5 (at d = 0): with sigma = 0.05 m and P_thresh = 0.45 a
cell is hard-blocked only when a return lies within 6 mm of its centre, so a thin wall whose
returns fall between cell centres blocks nothing and A* plans through it. We use instead

    P(c) = 2 * (1 - Phi(max(0, d - r_c) / sigma)),    r_c = max(inflation_m, resolution / sqrt(2))

which is 1 within the contact radius ``r_c`` (the footprint's inscribed radius plus margin) and
keeps the paper's Gaussian fall-off, now from 1 to 0, beyond it. ``r_c`` is never below half a cell diagonal: a return
anywhere inside a cell then sets that cell to 1, so every cell a wall passes through is blocked.
Those cells form a 4-connected chain, which 8-connected A* cannot cross diagonally. The hard
obstacle radius is ``r_c + sigma * Phi^-1(1 - P_thresh / 2)`` (0.243 m with the defaults: r_c is the
footprint's inscribed radius plus margin, 0.205 m, see ``shared.params.StackParams``).
``distance_from_occupancy`` inverts the mapping, so the planner grades its costs by distance
from the grid alone.

Conventions: the grid is square, of side ``2 * half_width_m``, its lower-left corner snapped to a
multiple of the resolution so that cells do not shift by fractions of a cell from scan to scan.
Cell ``(ix, iy)`` has its centre at ``origin + (i + 0.5) * resolution`` and is stored at
``prob[iy, ix]``. Heights are measured above the ground plane z = 0 of the world frame, so low
obstacles (a 0.15 m step) survive the ground filter whatever the sensor height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr, ndtri

from shared.params import GridParams

Cell = tuple[int, int]
"""A grid cell as (ix, iy): column along x, row along y."""

FloatArray = NDArray[np.float64]


def as_xy(value: ArrayLike, name: str) -> tuple[float, float]:
    """Validate a point (x, y); tuples of floats (the common case) skip the numpy conversion."""
    if isinstance(value, tuple) and len(value) == 2 and all(type(v) is float for v in value):
        x, y = value
    else:
        xy = np.asarray(value, dtype=float)
        if xy.shape != (2,):
            raise ValueError(f"{name} must be two finite numbers (x, y), got {value!r}")
        x, y = float(xy[0]), float(xy[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name} must be two finite numbers (x, y), got {value!r}")
    return x, y


def grid_cell_centers(origin_xy: tuple[float, float], resolution: float, cells: ArrayLike) -> FloatArray:
    """World centres (K, 2) of cells (K, 2) as (ix, iy) of a grid with this origin and resolution [m]."""
    return np.asarray(origin_xy) + (np.asarray(cells, dtype=float) + 0.5) * resolution


def as_points(points: ArrayLike, name: str = "points") -> FloatArray:
    """Validate a cloud: a float (N, 3) or (N, 2) array."""
    array = np.asarray(points, dtype=float)
    if array.ndim != 2 or array.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 3) or (N, 2), got {array.shape}")
    return array


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """A robot-centred occupancy grid: ``prob[iy, ix]`` in [0, 1], float32, read-only."""

    origin_xy: tuple[float, float]  # lower-left corner of cell (0, 0), world frame [m]
    resolution: float  # cell side Delta [m]
    prob: NDArray[np.float32]  # (ny, nx) occupancy P(c)
    p_thresh: float  # hard-obstacle threshold the grid was built for

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0.0):
            raise ValueError(f"resolution must be a positive number of metres, got {self.resolution!r}")
        if self.prob.ndim != 2 or min(self.prob.shape) < 1:
            raise ValueError(f"prob must be a non-empty (ny, nx) array, got shape {self.prob.shape}")
        if not 0.0 < self.p_thresh <= 1.0:
            raise ValueError(f"p_thresh must lie in (0, 1], got {self.p_thresh!r}")
        self.prob.setflags(write=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        ny, nx = self.prob.shape
        return int(ny), int(nx)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the covered square [m]."""
        ny, nx = self.shape
        x0, y0 = self.origin_xy
        return x0, y0, x0 + nx * self.resolution, y0 + ny * self.resolution

    @cached_property
    def blocked(self) -> NDArray[np.bool_]:
        """(ny, nx) mask of hard obstacles, ``prob >= p_thresh``."""
        mask = self.prob >= self.p_thresh
        mask.setflags(write=False)
        return mask

    def contains(self, xy: ArrayLike) -> bool:
        """Whether a world point lies inside the grid (lower and left edges included).

        Judged by the cell it falls in, so that ``world_to_cell`` of a contained point is always a
        valid index: at the upper edge ``x0 + nx * res`` and ``(x - x0) / res`` can round apart."""
        return self.in_bounds(self.world_to_cell(xy))

    def in_bounds(self, cell: Cell) -> bool:
        ny, nx = self.shape
        return 0 <= cell[0] < nx and 0 <= cell[1] < ny

    def world_to_cell(self, xy: ArrayLike) -> Cell:
        """The cell holding a world point; it may lie outside the grid (check ``in_bounds``)."""
        x, y = as_xy(xy, "xy")
        return (
            math.floor((x - self.origin_xy[0]) / self.resolution),
            math.floor((y - self.origin_xy[1]) / self.resolution),
        )

    def cell_to_world(self, cell: Cell) -> tuple[float, float]:
        """The world coordinates of a cell centre [m]."""
        centre = self.cell_centers(np.asarray([cell]))[0]
        return float(centre[0]), float(centre[1])

    def cell_centers(self, cells: NDArray[np.integer]) -> FloatArray:
        """World centres (K, 2) of cells given as a (K, 2) array of (ix, iy)."""
        return grid_cell_centers(self.origin_xy, self.resolution, cells)

    def segment_cells(self, a: ArrayLike, b: ArrayLike) -> tuple[NDArray[np.intp], FloatArray]:
        """Every grid cell the segment a-b passes through, in order, with the length inside each.

        Exact traversal (the segment is cut at every cell border it crosses), so a segment that
        clips a blocked cell's corner is seen to touch it. Returns cells (K, 2) as (ix, iy) and
        lengths (K,) [m]; parts of the segment outside the grid are left out.
        """
        (ax, ay), (bx, by) = as_xy(a, "a"), as_xy(b, "b")
        res = self.resolution
        ua, va = (ax - self.origin_xy[0]) / res, (ay - self.origin_xy[1]) / res
        du, dv = (bx - ax) / res, (by - ay) / res
        cuts = [np.array([0.0, 1.0])]
        for start, step in ((ua, du), (va, dv)):
            if step != 0.0:
                low, high = sorted((start, start + step))
                cuts.append((np.arange(math.ceil(low), math.floor(high) + 1, dtype=float) - start) / step)
        t = np.concatenate(cuts)
        t = np.unique(t[(t >= 0.0) & (t <= 1.0)])
        ny, nx = self.shape
        mid = 0.5 * (t[:-1] + t[1:])
        ix, iy = np.floor(ua + mid * du).astype(np.intp), np.floor(va + mid * dv).astype(np.intp)
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        lengths = np.diff(t) * (math.hypot(du, dv) * res)
        return np.column_stack([ix[inside], iy[inside]]), lengths[inside]


def filter_cloud(points: ArrayLike, robot_xy: ArrayLike, params: GridParams) -> FloatArray:
    """Keep the returns that can be obstacles: an (M, 3) subset of the (N, 3) world-frame cloud.

    Dropped: non-finite rows; ground (z < ground_z_m) and overhead (z > max_z_m) returns, heights
    above the world ground plane z = 0; the robot's own body (horizontal distance to the robot
    below self_radius_m); returns beyond max_range_m horizontally.
    """
    cloud = as_points(points)
    if cloud.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {cloud.shape}")
    rx, ry = as_xy(robot_xy, "robot_xy")
    cloud = np.ascontiguousarray(cloud)
    keep = _obstacle_mask(cloud, rx, ry, params.ground_z_m, params.max_z_m, params.self_radius_m, params.max_range_m)
    return np.compress(keep, cloud, axis=0)


@numba.njit("bool_[::1](float64[:, ::1], float64, float64, float64, float64, float64, float64)", cache=True, nogil=True)
def _obstacle_mask(
    cloud: FloatArray, rx: float, ry: float, ground: float, top: float, self_radius: float, max_range: float
) -> NDArray[np.bool_]:
    """The test of ``filter_cloud``, compiled: one pass over the returns (the numpy version, five
    masks over a 5,760-return scan, cost about 0.1 ms, and every scan is filtered three times: in
    the mapper, the MPC and the monitor). The horizontal distance is libm's hypot, as numpy's."""
    keep = np.zeros(cloud.shape[0], dtype=np.bool_)
    for i in range(cloud.shape[0]):
        x, y, z = cloud[i, 0], cloud[i, 1], cloud[i, 2]
        if math.isfinite(x) and math.isfinite(y) and ground <= z <= top:  # NaN fails the band too
            keep[i] = self_radius <= math.hypot(x - rx, y - ry) <= max_range
    return keep


def grid_geometry(center_xy: ArrayLike, params: GridParams) -> tuple[tuple[float, float], int]:
    """Origin (lower-left corner, snapped to the resolution) and cells per side of the grid."""
    cx, cy = as_xy(center_xy, "center_xy")
    res = params.resolution_m
    n = math.ceil(2.0 * params.half_width_m / res - 1e-9)
    half = 0.5 * n * res
    origin = (round((cx - half) / res) * res, round((cy - half) / res) * res)
    return origin, n


def contact_radius(params: GridParams) -> float:
    """``r_c`` [m]: P = 1 within it (see the module docstring)."""
    return max(params.inflation_m, params.resolution_m / math.sqrt(2.0))


def occupancy_from_distance(distance: ArrayLike, params: GridParams) -> FloatArray:
    """P = 2 * (1 - Phi(max(0, d - r_c) / sigma)); see the module docstring for why not eq. 6 as printed."""
    contact = contact_radius(params)
    excess = np.maximum(np.asarray(distance, dtype=float) - contact, 0.0)
    return 2.0 * ndtr(-excess / params.sigma_m)  # 1 - Phi(x) = Phi(-x)


def distance_from_occupancy(prob: ArrayLike, params: GridParams) -> FloatArray:
    """The inverse of ``occupancy_from_distance`` at cell centres: the distance to the nearest
    return [m], exact for 0 < P < 1 (out to r_c + 8 sigma), ``r_c`` where P = 1 (at most that),
    inf where P = 0. Lets the planner grade costs by distance from the grid alone."""
    p = np.asarray(prob, dtype=float)
    contact = contact_radius(params)
    with np.errstate(divide="ignore"):
        excess = -params.sigma_m * ndtri(np.clip(p, 0.0, 1.0) / 2.0)  # P = 2 Phi(-x/sigma)
    return np.where(p <= 0.0, np.inf, contact + np.maximum(excess, 0.0))
