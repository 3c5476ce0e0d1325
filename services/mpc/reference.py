"""MPC inputs from the planner's path and the LiDAR cloud (paper section III.D, eq. 15).

``reference_trajectory`` advances along the A* path at the cruise speed ``v_ref`` from the
arc length ``s0`` of the point of the path closest to the robot: s_k = min(s0 + v_ref*k*dt, L).
Advancing matters: the sigmoid barrier still costs about 28 at 1 m with the baseline weights,
so a reference pinned to the closest point would let the barrier hold the robot still.

``nearest_obstacles`` picks the M LiDAR returns nearest to the robot within the search radius
and fills the unused slots with far sentinels, so the NLP keeps one fixed parameter layout.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# Sentinel offset of unused obstacle slots [m]: the barrier is exactly 0 there (tanh saturates).
FAR_SENTINEL_M = 1.0e3


def wrap_angle(angle: float) -> float:
    """Angle wrapped into [-pi, pi) [rad]."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _as_pose(x0: object) -> FloatArray:
    pose = np.asarray(x0, dtype=np.float64).reshape(-1)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"x0 must be 3 finite numbers (x, y, psi), got {np.asarray(x0).tolist()!r}")
    return pose


def _as_path(path: object) -> FloatArray:
    points = np.asarray(path, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] == 0:
        raise ValueError(f"path must have shape (K, 2) with K >= 1, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("path contains non-finite coordinates")
    # Repeated waypoints have no tangent: drop zero-length segments.
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.any(np.diff(points, axis=0) != 0.0, axis=1)
    return points[keep]


def closest_arc_length(path: FloatArray, position: FloatArray) -> float:
    """Arc length [m] of the point of the polyline ``path`` (K >= 2) closest to ``position``."""
    starts, seg = path[:-1], np.diff(path, axis=0)
    seg_len2 = np.einsum("ij,ij->i", seg, seg)
    t = np.clip(np.einsum("ij,ij->i", position - starts, seg) / seg_len2, 0.0, 1.0)
    dist2 = np.sum((starts + t[:, None] * seg - position) ** 2, axis=1)
    i = int(np.argmin(dist2))
    cumulative = np.concatenate(([0.0], np.cumsum(np.sqrt(seg_len2))))
    return float(cumulative[i] + t[i] * math.sqrt(seg_len2[i]))


def reference_trajectory(path: object, x0: object, v_ref: float, N: int, dt: float) -> FloatArray:
    """Reference states (N+1, 3) [m, m, rad] along ``path`` (K, 2) from the robot pose ``x0``.

    Positions are linearly interpolated at s_k (eq. 15); yaw is the tangent of the segment that
    holds s_k, unwrapped so that psi_ref,0 lies within pi of the robot's yaw (a small wrapped
    error, no 2*pi jump). A one-point path gives a constant reference at that point with the
    robot's own yaw (a point has no tangent).
    """
    pose = _as_pose(x0)
    points = _as_path(path)
    if N < 1 or not (math.isfinite(v_ref) and v_ref >= 0.0) or not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"need N >= 1, v_ref >= 0 and dt > 0, got N={N}, v_ref={v_ref}, dt={dt}")
    ref = np.empty((N + 1, 3))
    if len(points) == 1:
        ref[:, :2] = points[0]
        ref[:, 2] = pose[2]
        return ref
    seg = np.diff(points, axis=0)
    cumulative = np.concatenate(([0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))))
    length = float(cumulative[-1])
    s0 = closest_arc_length(points, pose[:2])
    s = np.minimum(s0 + v_ref * dt * np.arange(N + 1), length)
    ref[:, 0] = np.interp(s, cumulative, points[:, 0])
    ref[:, 1] = np.interp(s, cumulative, points[:, 1])
    segment = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(seg) - 1)
    yaw = np.unwrap(np.arctan2(seg[segment, 1], seg[segment, 0]))
    ref[:, 2] = yaw + (pose[2] + wrap_angle(yaw[0] - pose[2]) - yaw[0])
    return ref


def nearest_obstacles(points: object, x0: object, M: int, radius: float) -> FloatArray:
    """The ``M`` points (M, 2) [m] of ``points`` (P, 2 or 3) nearest to the robot within ``radius``.

    Sorted nearest first; slots without a point within ``radius`` hold far sentinels
    ``FAR_SENTINEL_M`` away from the robot, where the barrier and its gradient vanish.
    """
    pose = _as_pose(x0)
    cloud = np.asarray(points, dtype=np.float64)
    if cloud.size == 0:
        cloud = np.empty((0, 2))
    if cloud.ndim != 2 or cloud.shape[1] not in (2, 3):
        raise ValueError(f"obstacle points must have shape (P, 2) or (P, 3), got {cloud.shape}")
    if M < 1 or not radius > 0.0:
        raise ValueError(f"need M >= 1 and radius > 0, got M={M}, radius={radius}")
    xy = cloud[:, :2]
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    dist2 = np.sum((xy - pose[:2]) ** 2, axis=1)
    inside = np.flatnonzero(dist2 <= radius * radius)
    if len(inside) > M:
        inside = inside[np.argpartition(dist2[inside], M - 1)[:M]]
    inside = inside[np.argsort(dist2[inside], kind="stable")]
    out = np.empty((M, 2))
    out[:] = pose[:2] + FAR_SENTINEL_M
    out[: len(inside)] = xy[inside]
    return out
