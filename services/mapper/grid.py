"""Local Gaussian occupancy grid (paper section III.B, eq. 6), rebuilt from every LiDAR scan.

Method: filter the cloud (``filter_cloud``), then for every cell centre find the 2-D distance
``d`` to the nearest return with a KD-tree (``scipy.spatial.cKDTree``) and map it to an
occupancy value ``P(c)``.

Change from the paper. Eq. 6, ``P = 1 - Phi(d / sigma)``, is at most 0.5 (at d = 0): with
sigma = 0.05 m and P_thresh = 0.45 a cell is hard-blocked only when a return lies within 6 mm of
its centre, so a thin wall whose returns fall between cell centres blocks nothing and A* plans
through it. We use instead

    P(c) = 2 * (1 - Phi(max(0, d - r_c) / sigma)),    r_c = max(inflation_m, resolution / sqrt(2))

which is 1 within the contact radius ``r_c`` (the footprint's inscribed radius plus margin) and
keeps the paper's Gaussian fall-off, now from 1 to 0, beyond it. ``r_c`` is never below half a cell diagonal: a return
anywhere inside a cell then sets that cell to 1, so every cell a wall passes through is blocked.
Those cells form a 4-connected chain, which 8-connected A* cannot cross diagonally. The hard
obstacle radius is ``r_c + sigma * Phi^-1(1 - P_thresh / 2)`` (0.243 m with the defaults: r_c is the
footprint's inscribed radius plus margin, 0.205 m, see ``shared.params.StackParams``).

Grazing walls. A LiDAR sweeping a wall at a shallow angle leaves returns far apart along it (at
5 m range and 15 degrees incidence, 2-degree azimuth steps land 0.7 m apart), and a chain of
blocked discs with gaps is no wall: A* slipped through and the robot oscillated at the fence.
``densify`` therefore joins each return to its nearest neighbours closer than ``bridge_gap_m``
with points every half cell before the distances are taken. Openings narrower than the gap are
closed; the gap is the body's width plus its margins (0.41 m), so no passable opening is lost.
Far along a grazing wall the returns are sparser
still (0.9 m apart at 4 m on E2's corridor, with the non-repetitive azimuth), and A* planned
through the gaps into a room the corridor has no door to, then away again a second later. So
two returns up to ``bridge_max_m`` apart are joined too when, seen from the robot, they lie
within ``bridge_angle_deg`` of each other: such an opening is narrower than two azimuth steps
of the LiDAR, i.e. not observed as open. A 1.0 m door seen face-on stays open out to 14 m
(with 4 degrees), one seen at 20 degrees incidence out to 4.9 m; nearer, it opens.

Short memory. A wall seen edge-on returns nothing: standing in a doorway the robot lost the
corridor wall beside the door, A* planned through where it had been a second before, and the
path flipped between the door and the phantom gap until the robot hit the jamb (E2
e2_dead_end). ``RecentReturns`` therefore keeps the returns of the last ``memory_s`` seconds
(thinned to one per half cell) and adds them to the scan, except where a newer ray has passed
through them: an older return is cleared when the newest scan has a return farther away in
the same bearing bin, so a pedestrian leaves no trail. This departs from the paper's grid
"rebuilt from each scan" in the amount of evidence only; the grid is still rebuilt every scan.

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

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.special import ndtr, ndtri

from shared.params import GridParams

Cell = tuple[int, int]
"""A grid cell as (ix, iy): column along x, row along y."""

FloatArray = NDArray[np.float64]


def _as_xy(value: ArrayLike, name: str) -> tuple[float, float]:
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


def _centers(origin_xy: tuple[float, float], resolution: float, cells: ArrayLike) -> FloatArray:
    return np.asarray(origin_xy) + (np.asarray(cells, dtype=float) + 0.5) * resolution


def _as_points(points: ArrayLike, name: str = "points") -> FloatArray:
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
        """Whether a world point lies inside the grid (lower and left edges included)."""
        x, y = _as_xy(xy, "xy")
        x_min, y_min, x_max, y_max = self.bounds
        return x_min <= x < x_max and y_min <= y < y_max

    def in_bounds(self, cell: Cell) -> bool:
        ny, nx = self.shape
        return 0 <= cell[0] < nx and 0 <= cell[1] < ny

    def world_to_cell(self, xy: ArrayLike) -> Cell:
        """The cell holding a world point; it may lie outside the grid (check ``in_bounds``)."""
        x, y = _as_xy(xy, "xy")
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
        return _centers(self.origin_xy, self.resolution, cells)

    def segment_cells(self, a: ArrayLike, b: ArrayLike) -> tuple[NDArray[np.intp], FloatArray]:
        """Every grid cell the segment a-b passes through, in order, with the length inside each.

        Exact traversal (the segment is cut at every cell border it crosses), so a segment that
        clips a blocked cell's corner is seen to touch it. Returns cells (K, 2) as (ix, iy) and
        lengths (K,) [m]; parts of the segment outside the grid are left out.
        """
        (ax, ay), (bx, by) = _as_xy(a, "a"), _as_xy(b, "b")
        res = self.resolution
        ua, va = (ax - self.origin_xy[0]) / res, (ay - self.origin_xy[1]) / res
        du, dv = (bx - ax) / res, (by - ay) / res
        cuts = {0.0, 1.0}
        for start, step in ((ua, du), (va, dv)):
            if step != 0.0:
                low, high = sorted((start, start + step))
                cuts.update((k - start) / step for k in range(math.ceil(low), math.floor(high) + 1))
        t = sorted(c for c in cuts if 0.0 <= c <= 1.0)
        length = math.hypot(du, dv) * res
        ny, nx = self.shape
        cells: list[tuple[int, int]] = []
        lengths: list[float] = []
        for t0, t1 in zip(t, t[1:], strict=False):
            mid = 0.5 * (t0 + t1)
            ix, iy = math.floor(ua + mid * du), math.floor(va + mid * dv)
            if 0 <= ix < nx and 0 <= iy < ny:
                cells.append((ix, iy))
                lengths.append((t1 - t0) * length)
        if len(t) < 2:  # a == b: the single cell holding the point
            cell = (math.floor(ua), math.floor(va))
            cells, lengths = ([cell], [0.0]) if self.in_bounds(cell) else ([], [])
        return np.asarray(cells, dtype=np.intp).reshape(-1, 2), np.asarray(lengths, dtype=float)


def filter_cloud(points: ArrayLike, robot_xy: ArrayLike, params: GridParams) -> FloatArray:
    """Keep the returns that can be obstacles: an (M, 3) subset of the (N, 3) world-frame cloud.

    Dropped: non-finite rows; ground (z < ground_z_m) and overhead (z > max_z_m) returns, heights
    above the world ground plane z = 0; the robot's own body (horizontal distance to the robot
    below self_radius_m); returns beyond max_range_m horizontally.
    """
    cloud = _as_points(points)
    if cloud.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {cloud.shape}")
    rx, ry = _as_xy(robot_xy, "robot_xy")
    finite = np.all(np.isfinite(cloud), axis=1)
    cloud = cloud[finite]
    z = cloud[:, 2]
    horizontal = np.hypot(cloud[:, 0] - rx, cloud[:, 1] - ry)
    keep = (
        (z >= params.ground_z_m)
        & (z <= params.max_z_m)
        & (horizontal >= params.self_radius_m)
        & (horizontal <= params.max_range_m)
    )
    return cloud[keep]


def grid_geometry(center_xy: ArrayLike, params: GridParams) -> tuple[tuple[float, float], int]:
    """Origin (lower-left corner, snapped to the resolution) and cells per side of the grid."""
    cx, cy = _as_xy(center_xy, "center_xy")
    res = params.resolution_m
    n = math.ceil(2.0 * params.half_width_m / res - 1e-9)
    half = 0.5 * n * res
    origin = (round((cx - half) / res) * res, round((cy - half) / res) * res)
    return origin, n


def nearest_return_distance(centers: FloatArray, points_xy: FloatArray, upper_bound: float = math.inf) -> FloatArray:
    """2-D distance from each centre (K, 2) to its nearest point in (M, 2), by KD-tree.

    inf where no point lies within ``upper_bound`` [m] (or M = 0); a finite bound lets the tree
    give up early on cells far from every return, which is most of them.
    """
    if len(points_xy) == 0:
        return np.full(len(centers), np.inf)
    distance, _ = cKDTree(points_xy, balanced_tree=False).query(centers, k=1, distance_upper_bound=upper_bound)
    return np.asarray(distance, dtype=float)


def _contact_radius(params: GridParams) -> float:
    return max(params.inflation_m, params.resolution_m / math.sqrt(2.0))


def occupancy_from_distance(distance: ArrayLike, params: GridParams) -> FloatArray:
    """P = 2 * (1 - Phi(max(0, d - r_c) / sigma)); see the module docstring for why not eq. 6 as printed."""
    contact = _contact_radius(params)
    excess = np.maximum(np.asarray(distance, dtype=float) - contact, 0.0)
    return 2.0 * ndtr(-excess / params.sigma_m)  # 1 - Phi(x) = Phi(-x)


def distance_from_occupancy(prob: ArrayLike, params: GridParams) -> FloatArray:
    """The inverse of ``occupancy_from_distance`` at cell centres: the distance to the nearest
    return [m], exact for 0 < P < 1 (out to r_c + 8 sigma), ``r_c`` where P = 1 (at most that),
    inf where P = 0. Lets the planner grade costs by distance from the grid alone."""
    p = np.asarray(prob, dtype=float)
    contact = _contact_radius(params)
    with np.errstate(divide="ignore"):
        excess = -params.sigma_m * ndtri(np.clip(p, 0.0, 1.0) / 2.0)  # P = 2 Phi(-x/sigma)
    return np.where(p <= 0.0, np.inf, contact + np.maximum(excess, 0.0))


def thin(points_xy: FloatArray, step: float) -> FloatArray:
    """The first point (in input order) of each ``step`` x ``step`` cell that holds any."""
    _, first = np.unique(np.floor(points_xy / step).astype(np.int64), axis=0, return_index=True)
    return points_xy[np.sort(first)]


def densify(
    points_xy: FloatArray,
    max_gap: float,
    step: float,
    neighbours: int = 4,
    *,
    viewpoint: ArrayLike | None = None,
    max_angle: float = 0.0,
    angular_max_gap: float = 0.0,
) -> FloatArray:
    """Points (thinned to one per ``step`` cell) plus points every ``step`` on each segment joining a
    point to one of its ``neighbours`` nearest, when the two are closer than ``max_gap``, or closer
    than ``angular_max_gap`` and within ``max_angle`` [rad] of each other seen from ``viewpoint``."""
    reach = max(max_gap, angular_max_gap if viewpoint is not None else 0.0)
    if len(points_xy) < 2 or reach <= step:
        return points_xy
    # One point per half-step cell first: returns of stacked rings share (x, y) and would use up the neighbours.
    points_xy = thin(points_xy, step)
    if len(points_xy) < 2 or neighbours < 1:  # nothing to join (and a k=1 query returns 1-D arrays)
        return points_xy
    k = min(neighbours + 1, len(points_xy))
    distance, index = cKDTree(points_xy).query(points_xy, k=k, distance_upper_bound=reach)
    joined = np.isfinite(distance) & (distance > step)
    if viewpoint is not None:
        bearing = np.arctan2(*(points_xy - np.asarray(viewpoint, dtype=float)).T[::-1])
        other = bearing[np.minimum(index, len(points_xy) - 1)]  # missing neighbours are masked below
        apart = np.abs(np.angle(np.exp(1j * (other - bearing[:, None]))))
        joined &= (distance <= max_gap) | (apart <= max_angle)
    rows, cols = np.nonzero(joined[:, 1:])
    if len(rows) == 0:
        return points_xy
    a, b = points_xy[rows], points_xy[index[rows, cols + 1]]
    lengths = distance[rows, cols + 1]
    t = np.arange(1, math.ceil(reach / step))[None, :] * (step / lengths[:, None])  # (pairs, S) along each segment
    inside = t < 1.0
    filled = a[:, None, :] + t[..., None] * (b - a)[:, None, :]
    return np.vstack([points_xy, filled[inside]])


class RecentReturns:
    """The returns of the last ``horizon_s`` seconds that no newer ray has seen through.

    ``update`` takes each filtered scan (world frame) and returns the scan's returns plus the
    remembered ones, thinned to one per ``step_m`` cell (``build_grid`` keeps one per half cell
    anyway: with ``from_params`` the grid is the same as from all of them); see "Short memory" in
    the module docstring. Time going backwards (a new episode) forgets everything.
    """

    def __init__(self, horizon_s: float, step_m: float, bearing_bin_rad: float, clear_margin_m: float) -> None:
        if horizon_s < 0 or step_m <= 0 or bearing_bin_rad <= 0 or clear_margin_m < 0:
            raise ValueError("RecentReturns needs horizon_s >= 0, step_m > 0, bearing_bin_rad > 0, clear_margin_m >= 0")
        self.horizon_s = horizon_s
        self.step_m = step_m
        self.bearing_bin_rad = bearing_bin_rad
        self.clear_margin_m = clear_margin_m
        self._points = np.zeros((0, 2))  # remembered returns, world xy [m], oldest scan first
        self._stamps = np.zeros(0)  # the stamp of each one's scan [s]

    @classmethod
    def from_params(cls, params: GridParams) -> RecentReturns:
        return cls(
            params.memory_s, params.resolution_m / 2.0, math.radians(params.memory_bearing_deg), params.memory_clear_m
        )

    def clear(self) -> None:
        self._points, self._stamps = np.zeros((0, 2)), np.zeros(0)

    def _polar(self, points_xy: FloatArray, robot: FloatArray) -> tuple[NDArray[np.intp], FloatArray]:
        offset = points_xy - robot
        bins = np.floor((np.arctan2(offset[:, 1], offset[:, 0]) + math.pi) / self.bearing_bin_rad).astype(np.intp)
        return bins, np.hypot(offset[:, 0], offset[:, 1])

    def update(self, stamp_s: float, points_xy: ArrayLike, robot_xy: ArrayLike) -> FloatArray:
        current = _as_points(points_xy)[:, :2]
        robot = np.asarray(_as_xy(robot_xy, "robot_xy"))
        if not math.isfinite(stamp_s):
            raise ValueError(f"stamp_s must be finite, got {stamp_s!r}")
        if len(self._stamps) and stamp_s < self._stamps[-1]:
            self.clear()
        thinned = thin(current, self.step_m)
        bins, ranges = self._polar(thinned, robot)
        farthest = np.full(math.ceil(2 * math.pi / self.bearing_bin_rad) + 1, -np.inf)
        np.maximum.at(farthest, bins, ranges)
        old_bins, old_ranges = self._polar(self._points, robot)
        keep = (stamp_s - self._stamps <= self.horizon_s) & ~(farthest[old_bins] > old_ranges + self.clear_margin_m)
        kept = self._points[keep]
        if self.horizon_s > 0:
            self._points = np.vstack([kept, thinned])
            self._stamps = np.concatenate([self._stamps[keep], np.full(len(thinned), stamp_s)])
        return np.vstack([thinned, kept])


def build_grid(points: ArrayLike, center_xy: ArrayLike, params: GridParams) -> OccupancyGrid:
    """The occupancy grid around ``center_xy`` from filtered returns (N, 3) or (N, 2), world frame.

    Only x and y of the returns matter here: the height filtering is ``filter_cloud``'s job.
    """
    cloud = _as_points(points)
    if not np.all(np.isfinite(cloud)):
        raise ValueError("points contain NaN or inf: pass them through filter_cloud first")
    origin, n = grid_geometry(center_xy, params)
    index = np.arange(n)
    ix, iy = np.meshgrid(index, index)  # (ny, nx) each, row = iy
    cells = np.column_stack([ix.ravel(), iy.ravel()])
    centers = _centers(origin, params.resolution_m, cells)
    # Beyond r_c + 8 sigma, P = 2 * (1 - Phi(8)) < 1e-15: treated as no return at all.
    returns = densify(
        cloud[:, :2],
        params.bridge_gap_m,
        params.resolution_m / 2.0,
        viewpoint=center_xy,
        max_angle=math.radians(params.bridge_angle_deg),
        angular_max_gap=params.bridge_max_m,
    )
    distance = nearest_return_distance(centers, returns, _contact_radius(params) + 8.0 * params.sigma_m)
    prob = occupancy_from_distance(distance, params).reshape(n, n).astype(np.float32)
    return OccupancyGrid(origin_xy=origin, resolution=params.resolution_m, prob=prob, p_thresh=params.p_thresh)
