"""The robot's footprint: one rectangle for every check of "does the body touch something".

The sim's contact check, the planner, the MPC and the collision monitor all use this one
rectangle, so what the stack keeps clear is what collides. A disc of the body's half width lets a
0.70 x 0.31 m body yawed 30 degrees off its travel sweep 0.62 m through a 0.4 m gap; the rectangle
does not. Poses are (x, y, yaw) in the world frame [m, m, rad]; twists (vx, vy, omega) are in the
body frame [m/s, m/s, rad/s], as the stack commands them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Footprint:
    """A rectangle centred on the body origin, length along body x, plus a safety margin.

    ``margin_m`` is the clearance the stack keeps on top of the bare rectangle; ``distance``
    and ``clearance`` measure from the bare rectangle, so callers compare them with the margin.
    """

    length_m: float = 0.70
    width_m: float = 0.31
    margin_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"footprint {name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0.0):
            raise ValueError(f"footprint margin_m must be >= 0, got {self.margin_m!r}")

    @property
    def half_length_m(self) -> float:
        return 0.5 * self.length_m

    @property
    def half_width_m(self) -> float:
        return 0.5 * self.width_m

    @property
    def inscribed_radius_m(self) -> float:
        """Any obstacle closer than this to the centre touches the body, whatever the yaw."""
        return min(self.half_length_m, self.half_width_m)

    @property
    def circumscribed_radius_m(self) -> float:
        """No obstacle farther than this from the centre can touch the body, whatever the yaw."""
        return math.hypot(self.half_length_m, self.half_width_m)

    def corners(self, pose: ArrayLike) -> FloatArray:
        """The four corners in the world frame, counter-clockwise from front-left, (4, 2) [m]."""
        x, y, yaw = _pose(pose)
        body = np.array(
            [
                [self.half_length_m, self.half_width_m],
                [-self.half_length_m, self.half_width_m],
                [-self.half_length_m, -self.half_width_m],
                [self.half_length_m, -self.half_width_m],
            ]
        )
        c, s = math.cos(yaw), math.sin(yaw)
        return body @ np.array([[c, s], [-s, c]]) + np.array([x, y])

    def distance(self, pose: ArrayLike, points: ArrayLike) -> FloatArray:
        """Signed distance from each point to the bare rectangle, (n,) [m]; negative inside."""
        return self.clearance_matrix(np.asarray(pose, dtype=float).reshape(1, 3), points)[0]

    def clearance(self, pose: ArrayLike, points: ArrayLike) -> float:
        """Least signed distance from the bare rectangle to any point [m]; inf for no points."""
        return float(self.clearances(np.asarray(pose, dtype=float).reshape(1, 3), points)[0])

    def clearances(self, poses: ArrayLike, points: ArrayLike) -> FloatArray:
        """Least signed distance to any point for each of m poses, (m,) [m]; inf for no points."""
        matrix = self.clearance_matrix(poses, points)
        if matrix.shape[1] == 0:
            return np.full(matrix.shape[0], math.inf)
        return np.asarray(matrix.min(axis=1), dtype=float)

    def clearance_matrix(self, poses: ArrayLike, points: ArrayLike) -> FloatArray:
        """Signed distance of every point to the rectangle at every pose, (m, n) [m]."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        return self.paired_clearance_matrix(poses, pts[None])

    def paired_clearance_matrix(self, poses: ArrayLike, points: ArrayLike) -> FloatArray:
        """Signed distance of points (m, n, 2) to the rectangle at poses (m, 3), pose i against its
        own points i (those predicted at that pose's time), (m, n) [m]; (1, n, 2) is every pose's."""
        from shared.footprint_distance import rectangle_distances  # numba, only where distances are measured

        poses_arr = np.asarray(poses, dtype=float).reshape(-1, 3)
        pts = np.asarray(points, dtype=float)
        pts = pts.reshape(1, *pts.shape) if pts.ndim == 2 else pts
        if pts.ndim != 3 or pts.shape[2] != 2:
            raise ValueError(f"points must have shape (m, n, 2) or (n, 2), got {pts.shape}")
        np.broadcast_shapes((len(poses_arr), 1), pts.shape[:2])  # a ValueError for shapes that do not pair up
        c, s = np.cos(poses_arr[:, 2]), np.sin(poses_arr[:, 2])
        xy = np.ascontiguousarray(poses_arr[:, :2])
        return rectangle_distances(xy, c, s, np.ascontiguousarray(pts), self.half_length_m, self.half_width_m)

    def covering_discs(self, count: int) -> tuple[FloatArray, float]:
        """``count`` equal discs along body x whose union covers the rectangle.

        Returns the disc centres in the body frame, (count, 2) [m], and their radius [m]. Each
        disc covers a ``length / count`` slice of the rectangle, so the radius is the half
        diagonal of that slice: the smallest that covers it.
        """
        if count < 1:
            raise ValueError(f"covering_discs needs at least one disc, got {count}")
        slice_length = self.length_m / count
        xs = -self.half_length_m + slice_length * (np.arange(count) + 0.5)
        centres = np.column_stack([xs, np.zeros(count)])
        return centres, math.hypot(0.5 * slice_length, self.half_width_m)


def sweep_poses(pose: ArrayLike, twist: ArrayLike, horizon_s: float, dt: float) -> FloatArray:
    """Poses of a body holding a constant body-frame twist, at t = 0, dt, ..., horizon_s, (m, 3).

    The arc is integrated exactly (the body velocity turns with the yaw), so a turning command
    sweeps the curve it really drives, not its tangent.
    """
    if not (dt > 0.0 and horizon_s >= 0.0 and math.isfinite(horizon_s)):
        raise ValueError(f"sweep_poses needs dt > 0 and a finite horizon >= 0, got dt={dt!r}, horizon={horizon_s!r}")
    x0, y0, yaw0 = _pose(pose)
    vx, vy, omega = (float(v) for v in np.asarray(twist, dtype=float).reshape(3))
    t = np.arange(int(math.floor(horizon_s / dt + 1e-9)) + 1) * dt
    yaw = yaw0 + omega * t
    if abs(omega) < 1e-9:
        c, s = math.cos(yaw0), math.sin(yaw0)
        x = x0 + (vx * c - vy * s) * t
        y = y0 + (vx * s + vy * c) * t
    else:
        dsin = (np.sin(yaw) - math.sin(yaw0)) / omega
        dcos = (np.cos(yaw) - math.cos(yaw0)) / omega
        x = x0 + vx * dsin + vy * dcos
        y = y0 - vx * dcos + vy * dsin
    return np.column_stack([x, y, yaw])


def _pose(pose: ArrayLike) -> tuple[float, float, float]:
    x, y, yaw = (float(v) for v in np.asarray(pose, dtype=float).reshape(3))
    return x, y, yaw
