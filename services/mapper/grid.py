"""The mapper's occupancy grid, rebuilt from every LiDAR scan (paper section III.B, eq. 6).

Method: filter the cloud (``shared.grid.filter_cloud``), then for every cell centre find the 2-D
distance ``d`` to the nearest return (``nearest_return_distance``) and map it to an
occupancy value ``P(c)`` (``shared.grid.occupancy_from_distance``; the grid type, its conventions
and why the mapping departs from eq. 6 as printed are in ``shared.grid``).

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
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.cells import first_per_cell
from shared.grid import (
    FloatArray,
    OccupancyGrid,
    as_points,
    as_xy,
    contact_radius,
    grid_cell_centers,
    grid_geometry,
    occupancy_from_distance,
)
from shared.params import GridParams


def nearest_return_distance(
    origin_xy: tuple[float, float], resolution: float, n: int, points_xy: FloatArray, upper_bound: float
) -> FloatArray:
    """2-D distance from each centre of the n x n grid at ``origin_xy`` (row-major, row = iy) to
    its nearest point in (M, 2); inf where none lies within ``upper_bound`` [m] (exclusive).

    Each point updates the cells within ``upper_bound`` of it, in a compiled loop (numba: compiled
    when the module is imported, once per machine, then loaded from its cache): about 1.8 ms for
    E2's ~2,700 densified returns, where a KD-tree queried from every centre (the earlier method)
    took about 4.9 ms. The distance is the tree's arithmetic, sqrt(dx^2 + dy^2) from the same
    centres, so the grid is the same to the last bit.
    """
    if not (math.isfinite(upper_bound) and upper_bound > 0.0):
        raise ValueError(f"upper_bound must be finite and > 0, got {upper_bound}")
    index = np.arange(n)
    ix, iy = np.meshgrid(index, index)  # (ny, nx) each, row = iy
    centers = grid_cell_centers(origin_xy, resolution, np.column_stack([ix.ravel(), iy.ravel()]))
    points = np.ascontiguousarray(points_xy, dtype=np.float64).reshape(-1, 2)
    return np.asarray(_nearest_within(centers, n, origin_xy[0], origin_xy[1], resolution, points, upper_bound))


@numba.njit(
    "float64[::1](float64[:, ::1], int64, float64, float64, float64, float64[:, ::1], float64)", cache=True, nogil=True
)
def _nearest_within(
    centers: FloatArray, n: int, origin_x: float, origin_y: float, resolution: float, points: FloatArray, bound: float
) -> FloatArray:
    """The loop of ``nearest_return_distance``: each point visits the rows within ``bound`` of it
    and, in each, the cells within the disk's chord (a cell more on either side for the rounding).
    The minimum is taken over squared distances and rooted once: the root is monotonic, so that
    is the minimum of the roots."""
    nearest_sq = np.full(n * n, np.inf)
    reach = math.ceil(bound / resolution) + 1
    for p in range(points.shape[0]):
        px, py = points[p, 0], points[p, 1]
        u, v = (px - origin_x) / resolution - 0.5, (py - origin_y) / resolution - 0.5  # centres at integers
        for iy in range(max(math.floor(v) - reach, 0), min(math.floor(v) + reach + 2, n)):
            dy = centers[iy * n, 1] - py
            if abs(dy) >= bound:
                continue
            chord = math.sqrt(bound * bound - dy * dy) / resolution
            for ix in range(max(math.floor(u - chord), 0), min(math.floor(u + chord) + 2, n)):
                k = iy * n + ix
                dx = centers[k, 0] - px
                d_sq = dx * dx + dy * dy
                if d_sq < nearest_sq[k]:
                    nearest_sq[k] = d_sq
    distance = np.sqrt(nearest_sq)
    for k in range(n * n):
        if not distance[k] < bound:
            distance[k] = np.inf
    return distance


def k_nearest(points_xy: FloatArray, k: int, reach: float) -> tuple[FloatArray, NDArray[np.intp]]:
    """``scipy.spatial.cKDTree(points_xy).query(points_xy, k, distance_upper_bound=reach)``: for
    each point its ``k`` nearest points closer than ``reach`` (itself first), nearest first, as
    distances (n, k) and indices (n, k); inf and n where there are fewer. The same distances to
    the last bit (the tree's arithmetic, sqrt(dx^2 + dy^2)); the mapper's points are a few
    hundred to a few thousand, where building and querying the tree cost about 0.8 ms a scan."""
    if not (math.isfinite(reach) and reach > 0.0) or k < 1:
        raise ValueError(f"k_nearest needs k >= 1 and a finite reach > 0, got {k}, {reach}")
    points = np.ascontiguousarray(points_xy, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain NaN or inf")
    return _k_nearest(points, k, reach)


SQUARES_PER_REACH = 8  # k_nearest's squares: side reach / 8, searched ring by ring from the point's own
TABLE_SQUARES = 1024  # at most this many squares along a side of k_nearest's table (wider clouds: larger squares)


@numba.njit("Tuple((float64[:, ::1], intp[:, ::1]))(float64[:, ::1], int64, float64)", cache=True, nogil=True)
def _k_nearest(points: FloatArray, k: int, reach: float) -> tuple[FloatArray, NDArray[np.intp]]:
    """The loop of ``k_nearest``: the points are sorted into squares (a table of where each
    square's points start), and each point searches the rings of squares around its own, nearest
    ring first, keeping the ``k`` nearest in order (the earlier-seen first among equal
    distances). A ring whose squares all lie farther than the k-th nearest found so far (or than
    ``reach``) ends the search."""
    n = points.shape[0]
    distance = np.full((n, k), np.inf)
    index = np.full((n, k), n, dtype=np.intp)
    if n == 0:
        return distance, index
    x0, y0 = points[:, 0].min(), points[:, 1].min()
    span = max(points[:, 0].max() - x0, points[:, 1].max() - y0)
    side = max(reach / SQUARES_PER_REACH, span / TABLE_SQUARES)
    rings = math.ceil(reach / side) + 1  # a point nearer than reach lies within this many squares
    cx = np.floor((points[:, 0] - x0) / side).astype(np.int64) + rings  # offset: every ring stays on the table
    cy = np.floor((points[:, 1] - y0) / side).astype(np.int64) + rings
    rows = cy.max() + rings + 1
    keys = cx * rows + cy
    order = np.argsort(keys, kind="mergesort")
    starts = np.zeros((cx.max() + rings + 1) * rows + 1, dtype=np.int64)  # square key -> its points in order
    for key in keys:
        starts[key + 1] += 1
    starts = np.cumsum(starts)
    bound_sq = reach * reach
    best_sq = np.empty(k)
    for i in range(n):
        found = 0
        px, py = points[i, 0], points[i, 1]
        for ring in range(rings + 1):
            nearest = max(ring - 1, 0) * side * (1.0 - 1e-9)  # no point of this ring is nearer (rounding spared)
            limit = best_sq[k - 1] if found == k else bound_sq
            if nearest * nearest > limit:
                break
            for sx in range(cx[i] - ring, cx[i] + ring + 1):
                edge = sx == cx[i] - ring or sx == cx[i] + ring
                for sy in range(cy[i] - ring, cy[i] + ring + 1, 1 if edge else 2 * ring):
                    key = sx * rows + sy
                    for s in range(starts[key], starts[key + 1]):
                        j = order[s]
                        dx, dy = px - points[j, 0], py - points[j, 1]
                        d_sq = dx * dx + dy * dy
                        if not d_sq < bound_sq or (found == k and not d_sq < best_sq[k - 1]):
                            continue
                        slot = min(found, k - 1)  # insert in order, dropping the farthest when full
                        while slot > 0 and d_sq < best_sq[slot - 1]:
                            best_sq[slot] = best_sq[slot - 1]
                            index[i, slot] = index[i, slot - 1]
                            slot -= 1
                        best_sq[slot] = d_sq
                        index[i, slot] = j
                        found = min(found + 1, k)
        for slot in range(found):
            distance[i, slot] = math.sqrt(best_sq[slot])
    return distance, index


def thin(points_xy: FloatArray, step: float) -> FloatArray:
    """The first point (in input order) of each ``step`` x ``step`` cell that holds any."""
    return points_xy[first_per_cell(points_xy, step)]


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
    distance, index = k_nearest(points_xy, k, reach)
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
    pair, _ = np.nonzero(inside)  # only the points inside their segment are made, pair by pair in order
    filled = a[pair] + t[inside][:, None] * (b - a)[pair]
    return np.vstack([points_xy, filled])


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
        current = as_points(points_xy)[:, :2]
        robot = np.asarray(as_xy(robot_xy, "robot_xy"))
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
    cloud = as_points(points)
    if not np.all(np.isfinite(cloud)):
        raise ValueError("points contain NaN or inf: pass them through filter_cloud first")
    origin, n = grid_geometry(center_xy, params)
    # Beyond r_c + 8 sigma, P = 2 * (1 - Phi(8)) < 1e-15: treated as no return at all.
    returns = densify(
        cloud[:, :2],
        params.bridge_gap_m,
        params.resolution_m / 2.0,
        viewpoint=center_xy,
        max_angle=math.radians(params.bridge_angle_deg),
        angular_max_gap=params.bridge_max_m,
    )
    distance = nearest_return_distance(
        origin, params.resolution_m, n, returns, contact_radius(params) + 8.0 * params.sigma_m
    )
    prob = occupancy_from_distance(distance, params).reshape(n, n).astype(np.float32)
    return OccupancyGrid(origin_xy=origin, resolution=params.resolution_m, prob=prob, p_thresh=params.p_thresh)
