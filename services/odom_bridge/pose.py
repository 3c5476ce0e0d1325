"""Odometry to the stack's one pose representation (REP-103: x forward, y left, z up, yaw CCW).

Whatever the source (the simulator's ground truth, the Go2's nav_msgs/Odometry), the stack sees a
``Pose2D`` with yaw wrapped to (-pi, pi] and velocities in the body frame.
"""

from __future__ import annotations

import math


def wrap_angle(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def world_to_body_velocity(vx_world: float, vy_world: float, yaw: float) -> tuple[float, float]:
    """Rotate a world-frame planar velocity into the body frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx_world + s * vy_world, -s * vx_world + c * vy_world
