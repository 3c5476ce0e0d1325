"""Where the LiDAR sits on the robot: the sensor extrinsic, and the Go2's.

The ros2_adapter moves each cloud from the sensor frame into the odometry frame through this
extrinsic; the sim's bridge mode moves its world-frame returns into the sensor frame through the
same one, so both must read it from here.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["GO2_BASE_HEIGHT_M", "GO2_L1_EXTRINSIC", "SensorExtrinsic", "ground_extrinsic"]


@dataclass(frozen=True, slots=True)
class SensorExtrinsic:
    """Pose of the sensor frame in the body frame (translation [m], ROS RPY angles [rad])."""

    x: float = 0.0  # [m]
    y: float = 0.0  # [m]
    z: float = 0.0  # [m]
    roll: float = 0.0  # [rad] about body x
    pitch: float = 0.0  # [rad] about body y
    yaw: float = 0.0  # [rad] about body z

    def __post_init__(self) -> None:
        values = (self.x, self.y, self.z, self.roll, self.pitch, self.yaw)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"SensorExtrinsic values must be finite, got {values}")

    def rotation(self) -> np.ndarray:
        """3x3 rotation sensor -> body: Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        return np.array(
            [
                [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr],
            ]
        )

    def translation(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


# Go2 L1 LiDAR mount, APPROXIMATE: the L1 sits at the front of the head, ~0.29 m ahead
# of the body origin and ~0.05 m below it, pitched ~165 deg (mounted inverted, looking
# forward and down).  Values follow Unitree's public Go2 description (its "radar" joint)
# as recalled, not a measurement of ``utlidar_lidar``: check on the robot with
# ``ros2 run tf2_ros tf2_echo base_link utlidar_lidar`` (or by the floor's height in the
# transformed cloud) and pass your own SensorExtrinsic.
GO2_L1_EXTRINSIC = SensorExtrinsic(x=0.28945, y=0.0, z=-0.046825, roll=0.0, pitch=2.8782, yaw=0.0)

# base_link of a standing Go2 above the ground, APPROXIMATE (check on the robot: the floor of
# the transformed cloud must lie at z = 0) [m]
GO2_BASE_HEIGHT_M = 0.32


def ground_extrinsic(lidar_in_body: SensorExtrinsic, base_height_m: float) -> SensorExtrinsic:
    """The LiDAR pose relative to the body's ground projection (base_footprint), not base_link.

    Planar odometry drops the body's height, so without this the cloud's z would be relative
    to base_link and the floor would sit at -base_height instead of 0.
    """
    return dataclasses.replace(lidar_in_body, z=lidar_in_body.z + base_height_m)
