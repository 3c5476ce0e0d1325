"""The simulator's bridge mode: the sim speaks as a Go2 behind zenoh-bridge-ros2dds.

With ``--bridge`` the sim exchanges with the stack exactly the raw CDR messages, on exactly the
keys, that zenoh-bridge-ros2dds carries for a Go2 (deploy/go2/), so the go2 launch profile can
be tested end to end without a robot:

* nav_msgs/Odometry on ``utlidar/robot_odom`` at 50 Hz (frame ``odom``, child ``base_link``,
  twist in the body frame). The sim ticks at 20 Hz; the samples between two ticks carry the
  tick's odometry forward at its body twist (exact SE(2) integration). The 50 Hz grid is
  anchored at tick 0, so every 10 Hz cloud stamp falls on a sample that is the tick's own pose;
* sensor_msgs/PointCloud2 on ``utlidar/cloud`` at 10 Hz in the sensor frame ``utlidar_lidar``:
  the world-frame returns moved into the sensor frame through the *true* pose (where the
  sensor really was) and the extrinsic the adapter uses, the inverse of its ``cloud_to_odom``;
* each goal of the task once, as geometry_msgs/PoseStamped on ``goal_pose`` in frame ``odom``,
  as RViz sends one;
* commands from geometry_msgs/Twist on ``cmd_vel`` instead of our VelocityCommand.

Sim time t is stamped as wall time ``epoch + wall0 + t`` (wall0: the episode's start on the
monotonic clock), so stamps are regular and a cloud and its odometry sample share one stamp.
The episode protocol (EpisodeStart, Ready, the clock) is not used: a robot has none.
"""

from __future__ import annotations

import math
import time

import numpy as np
import zenoh

from services.sim.physics import RobotState, se2_integrate
from shared.schemas import Header, MessageError, VelocityCommand
from shared.schemas.cdr import CdrError, decode_twist, encode_odometry, encode_pointcloud2, encode_pose_stamped
from shared.schemas.keys import CLOUD_KEY, CMD_VEL_KEY, GOAL_KEY, ODOM_KEY, ros_key
from shared.sensor_mount import GO2_BASE_HEIGHT_M, GO2_L1_EXTRINSIC, SensorExtrinsic, ground_extrinsic

ODOM_PERIOD_S = 0.02  # 50 Hz, like the Go2's /utlidar/robot_odom
SENSOR_FRAME = "utlidar_lidar"
EPS_S = 1e-6  # [s] slack when comparing sim times built from sums of ticks


def world_to_sensor(
    points_world: np.ndarray, pose_xy_yaw: tuple[float, float, float], extrinsic: SensorExtrinsic
) -> np.ndarray:
    """(N, 3) world points into the sensor frame: p_s = R_s^T (Rz(-yaw) (p - (x, y, 0)) - t_s).

    The exact inverse of ``cloud_to_odom`` of the ros2_adapter (services/ros2_adapter/frames.py) for the same pose and
    extrinsic; float64 inside, float32 out (the wire type).
    """
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_world must be an (N, 3) array, got shape {pts.shape}")
    x, y, yaw = pose_xy_yaw
    c, s = math.cos(yaw), math.sin(yaw)
    body = (pts - np.array([x, y, 0.0])) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return ((body - extrinsic.translation()) @ extrinsic.rotation()).astype(np.float32)


class BridgeIO:
    """The Go2's side of the bridge for one sim process: CDR publishers and the command key.

    Not thread-safe: the sim's episode loop (main thread) calls every method; the command
    subscription is the sim's own (``cmd_vel_key``), feeding its command queue.
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        ros_namespace: str = "",
        extrinsic: SensorExtrinsic = GO2_L1_EXTRINSIC,
        base_height_m: float = GO2_BASE_HEIGHT_M,
    ) -> None:
        self.extrinsic = ground_extrinsic(extrinsic, base_height_m)
        self.cmd_vel_key = ros_key(ros_namespace, CMD_VEL_KEY)
        self._odom = session.declare_publisher(ros_key(ros_namespace, ODOM_KEY))
        self._cloud = session.declare_publisher(ros_key(ros_namespace, CLOUD_KEY))
        self._goal = session.declare_publisher(ros_key(ros_namespace, GOAL_KEY))
        self._epoch = time.time() - time.monotonic()  # monotonic -> wall clock [s]
        self._wall0 = time.monotonic()
        self._sample = 0  # index of the next 50 Hz odometry sample of the episode

    def start(self, wall0: float) -> None:
        """A new episode whose sim time 0 is ``wall0`` on the monotonic clock."""
        self._wall0 = wall0
        self._sample = 0

    def stamp(self, t: float) -> float:
        """Wall-clock stamp of sim time ``t`` [s]."""
        return self._epoch + self._wall0 + t

    def publish_goal(self, x: float, y: float, t: float) -> None:
        self._goal.put(encode_pose_stamped(x, y, 0.0, stamp_s=self.stamp(t), frame_id="odom"))

    def publish_cloud(self, points_world: np.ndarray, truth: RobotState, t: float) -> None:
        sensor = world_to_sensor(points_world, (truth.x, truth.y, truth.yaw), self.extrinsic)
        self._cloud.put(encode_pointcloud2(sensor, self.stamp(t), SENSOR_FRAME))

    def publish_odometry(self, odom: RobotState, t: float) -> None:
        """The 50 Hz samples due by sim time ``t`` (``odom`` is the odometry at ``t``)."""
        self._samples_until(odom, t, t + EPS_S, sleep=False)

    def wait(self, odom: RobotState, t: float, t_next: float) -> None:
        """Sleep until sim time ``t_next`` on the wall clock, publishing the samples before it."""
        self._samples_until(odom, t, t_next - EPS_S, sleep=True)
        time.sleep(max(0.0, self._wall0 + t_next - time.monotonic()))

    def _samples_until(self, odom: RobotState, t: float, until: float, *, sleep: bool) -> None:
        while (sample_t := self._sample * ODOM_PERIOD_S) <= until:
            if sleep:
                time.sleep(max(0.0, self._wall0 + sample_t - time.monotonic()))
            x, y, yaw = se2_integrate(odom.x, odom.y, odom.yaw, odom.vx, odom.vy, odom.omega, sample_t - t)
            payload = encode_odometry(x, y, yaw, odom.vx, odom.vy, odom.omega, stamp_s=self.stamp(sample_t))
            self._odom.put(payload)
            self._sample += 1

    def command(self, payload: bytes) -> VelocityCommand:
        """A Twist from ``cmd_vel`` as the sim's command; ``MessageError`` when malformed."""
        try:
            twist = decode_twist(payload)
        except CdrError as error:
            raise MessageError(self.cmd_vel_key, str(error)) from None
        header = Header(stamp=time.time(), frame_id="base_link")
        return VelocityCommand(header=header, vx=twist.vx, vy=twist.vy, omega=twist.omega)
