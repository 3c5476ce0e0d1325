"""LiDAR sensor-to-odom transform for the Go2, and an odometry pose history.

A cloud arrives in the sensor frame (``utlidar_lidar`` for ``/utlidar/cloud``).  To use it
in the odom frame we apply the fixed sensor extrinsic (sensor -> body, ROS RPY convention:
R = Rz(yaw) Ry(pitch) Rx(roll), i.e. fixed-axis x-y-z) and then the planar body pose
(x, y, yaw) that odometry reported *at the cloud's stamp*, interpolated by
:class:`PoseHistory` (linear in x, y; shortest-arc in yaw).

The body pose is planar: the body's roll, pitch and height are ignored, so output z is the
height above the body origin [m], not above the ground.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from shared.sensor_mount import SensorExtrinsic

__all__ = ["PoseHistory", "cloud_to_odom"]


def cloud_to_odom(
    points_sensor: np.ndarray,
    extrinsic: SensorExtrinsic,
    pose_xy_yaw_at_stamp: tuple[float, float, float],
) -> np.ndarray:
    """Transform (N, 3) sensor-frame points to the odom frame: p = Rz(yaw)(R_s p + t_s) + (x, y, 0).

    Both transforms are folded into one 3x3 matrix and one offset, so this is a single
    (N, 3) @ (3, 3) product.  The result keeps the input's float dtype (float32 clouds stay
    float32).
    """
    pts = np.asarray(points_sensor)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.floating):
        raise ValueError(f"points_sensor must be a float (N, 3) array, got {pts.shape} {pts.dtype}")
    px, py, pyaw = (float(v) for v in pose_xy_yaw_at_stamp)
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pyaw)):
        raise ValueError(f"pose must be finite, got {pose_xy_yaw_at_stamp}")
    c, s = math.cos(pyaw), math.sin(pyaw)
    body_to_odom = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rotation = body_to_odom @ extrinsic.rotation()
    offset = body_to_odom @ extrinsic.translation() + np.array([px, py, 0.0])
    return (pts @ rotation.T.astype(pts.dtype)) + offset.astype(pts.dtype)


def _wrap(angle: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


class PoseHistory:
    """Ring buffer of timestamped planar odometry poses, queried at a cloud's stamp.

    It keeps at least the newest ``capacity`` poses (trimmed in blocks of ``capacity``).
    Poses must arrive in increasing stamp order; an out-of-order or repeated stamp is
    refused (``push`` returns False) so a late message can never bend the history.
    ``pose_at`` interpolates between the two bracketing samples; outside the stored span
    it clamps to the nearest end.  It returns None when the stamp is more than
    ``max_gap_s`` from usable data: beyond either end, or between two samples more than
    ``max_gap_s`` apart (odometry dropped out, interpolation would be a guess).
    Not thread-safe: one owner pushes and queries.
    """

    def __init__(self, *, capacity: int = 512, max_gap_s: float = 0.25) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        if not (math.isfinite(max_gap_s) and max_gap_s > 0.0):
            raise ValueError(f"max_gap_s must be positive and finite, got {max_gap_s}")
        self._capacity = capacity
        self._max_gap_s = max_gap_s  # [s]
        self._stamps: list[float] = []  # [s], strictly increasing
        self._poses: list[tuple[float, float, float]] = []  # (x [m], y [m], yaw [rad])

    def __len__(self) -> int:
        return len(self._stamps)

    def push(self, stamp_s: float, x: float, y: float, yaw: float) -> bool:
        """Append a pose; False (and nothing stored) for a non-finite or non-increasing stamp."""
        if not all(math.isfinite(v) for v in (stamp_s, x, y, yaw)):
            return False
        if self._stamps and stamp_s <= self._stamps[-1]:
            return False
        self._stamps.append(stamp_s)
        self._poses.append((x, y, _wrap(yaw)))
        if len(self._stamps) > 2 * self._capacity:  # trim in blocks: amortised O(1) push
            del self._stamps[: -self._capacity]
            del self._poses[: -self._capacity]
        return True

    def pose_at(self, stamp_s: float) -> tuple[float, float, float] | None:
        """(x, y, yaw) at ``stamp_s``, interpolated or clamped; None when too far from data."""
        stamps = self._stamps
        if not stamps or not math.isfinite(stamp_s):
            return None
        i = bisect.bisect_left(stamps, stamp_s)
        if i == len(stamps):  # after the newest sample
            return self._poses[-1] if stamp_s - stamps[-1] <= self._max_gap_s else None
        if stamps[i] == stamp_s:
            return self._poses[i]
        if i == 0:  # before the oldest sample
            return self._poses[0] if stamps[0] - stamp_s <= self._max_gap_s else None
        t0, t1 = stamps[i - 1], stamps[i]
        if t1 - t0 > self._max_gap_s:
            return None
        (x0, y0, a0), (x1, y1, a1) = self._poses[i - 1], self._poses[i]
        u = (stamp_s - t0) / (t1 - t0)
        return (x0 + u * (x1 - x0), y0 + u * (y1 - y0), _wrap(a0 + u * _wrap(a1 - a0)))
