"""ros2_adapter service: the stack's side of zenoh-bridge-ros2dds on a Unitree Go2.

The bridge carries ROS 2 messages over Zenoh as raw CDR, on keys that are the ROS 2 names
without the leading ``/`` (prefixed by the bridge's namespace, ``--ros-namespace``). This
process turns them into the stack's messages and back:

* ``utlidar/robot_odom`` (nav_msgs/Odometry) feeds a :class:`PoseHistory` (the pose itself
  reaches the stack through ``odom_bridge --source go2``);
* ``utlidar/cloud`` (sensor_msgs/PointCloud2, sensor frame) is moved into the odometry frame
  through the LiDAR extrinsic and the odometry pose *at the cloud's stamp*, then published as
  a ``PointCloud`` on ``<ns>/sensors/cloud`` stamped with the cloud's stamp. A cloud newer than
  the newest odometry waits (the newest one only) until odometry passes its stamp;
* ``goal_pose`` (geometry_msgs/PoseStamped, as RViz and Foxglove send it) becomes a ``Goal`` on
  ``<ns>/goal`` with a new ``goal_id``;
* ``<ns>/control/cmd_vel`` (our ``VelocityCommand``) is clipped per axis to the robot limits of
  the ``--params`` file as read at start (no message can change them), the last line of defence,
  and sent as geometry_msgs/Twist on ``cmd_vel`` on a
  real-time, express publisher that drops rather than queues under congestion (a command stamped
  older than ``tracker.stale_after_s``, ahead of this host's clock, or before the last one sent
  goes out as zero: ``shared.runtime.watchdog.stamp_fresh``); with
  ``--sport-api`` also as a Go2 sport Move request (StopMove for a zero command) on
  ``api/sport/request``. A watchdog sends one zero Twist (and StopMove) when no fresh command
  has come for ``COMMAND_TIMEOUT_S`` (so within 0.25 s of the last), then stays silent until commands return: the
  robot stops by itself whichever process upstream dies or freezes.

Cloud z is the height above the ground: the extrinsic is taken to the body's ground projection
by adding ``--base-height``, so the mapper's ground and height filters apply as in the sim.
A malformed payload is counted in health (``bad_messages``) and reported, never fatal.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import zenoh

from services.ros2_adapter.frames import PoseHistory, cloud_to_odom
from shared.runtime.service import Loop, ServiceShell, main_for
from shared.runtime.watchdog import WATCHDOG_PERIOD_S, CommandWatchdog, stamp_fresh
from shared.schemas import Goal, Header, PointCloud, VelocityCommand
from shared.schemas.cdr import (
    CdrError,
    CloudFrame,
    decode_odometry,
    decode_pointcloud2,
    decode_pose_stamped,
    encode_sport_move,
    encode_sport_stop,
    encode_twist,
)
from shared.schemas.keys import CLOUD_KEY, CMD_VEL_KEY, GOAL_KEY, ODOM_KEY, SPORT_KEY, ros_key
from shared.sensor_mount import GO2_BASE_HEIGHT_M, GO2_L1_EXTRINSIC, SensorExtrinsic, ground_extrinsic

NAME = "ros2_adapter"
ODOM_MAX_GAP_S = 0.25  # a cloud further than this from odometry samples is dropped [s]


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _finite(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def parse_key(text: str) -> str:
    """A ROS key or namespace flag: plain key segments, a leading ``/`` dropped ("" and "/": none)."""
    try:
        return ros_key("", text) if text.strip("/") else ""
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def parse_extrinsic(text: str) -> SensorExtrinsic:
    """``x,y,z,roll,pitch,yaw`` ([m], [rad]) for ``--extrinsic``."""
    try:
        values = [float(v) for v in text.split(",")]
        if len(values) != 6:
            raise ValueError
        return SensorExtrinsic(*values)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected six finite numbers x,y,z,roll,pitch,yaw, got {text!r}") from None


class Ros2Adapter:
    """CDR <-> stack messages for one robot; handlers run on the shell's main thread."""

    def __init__(self, shell: ServiceShell) -> None:
        self.shell = shell
        self.limits = shell.params.limits  # from the --params file, read once at start
        extra = shell.options.extra
        ros_ns: str = extra.get("ros_namespace") or ""
        self.extrinsic = ground_extrinsic(
            extra.get("extrinsic", GO2_L1_EXTRINSIC), extra.get("base_height", GO2_BASE_HEIGHT_M)
        )
        self.goal_tolerance_m: float = extra.get("goal_tolerance", 0.5)
        self.history = PoseHistory(max_gap_s=ODOM_MAX_GAP_S)
        self.odom_frame = ""
        self.newest_odom_s = -math.inf
        self.pending: CloudFrame | None = None  # the newest cloud waiting for odometry to pass its stamp
        # Goal and request ids start from the wall clock, so they stay new across restarts.
        self.next_goal_id = time.time_ns() // 1_000_000
        self.next_request_id = self.next_goal_id
        self.twist_pub = self._realtime_publisher(ros_key(ros_ns, extra.get("cmd_vel_key") or CMD_VEL_KEY))
        sport_key = ros_key(ros_ns, extra.get("sport_key") or SPORT_KEY)
        self.sport_pub = self._realtime_publisher(sport_key) if extra.get("sport_api") else None
        shell.subscribe_raw(ros_key(ros_ns, extra.get("odom_key") or ODOM_KEY), self.on_odometry)
        shell.subscribe_raw(ros_key(ros_ns, extra.get("cloud_key") or CLOUD_KEY), self.on_cloud)
        shell.subscribe_raw(ros_key(ros_ns, extra.get("goal_key") or GOAL_KEY), self.on_goal)
        self.watchdog = CommandWatchdog()
        self.command_stamp = -math.inf  # the stamp of the last command sent on
        shell.subscribe(shell.keys.cmd_vel, VelocityCommand, self.on_command)
        shell.add_loop(Loop("watchdog", 1, WATCHDOG_PERIOD_S, {}, self.watch, wall_only=True))
        shell.on_close(self.stop_robot)

    def _realtime_publisher(self, key: str) -> zenoh.Publisher:
        """Highest priority, sent at once (no batching), dropped rather than queued when congested:
        a late velocity command is worse than a missing one."""
        return self.shell.session.declare_publisher(
            key, priority=zenoh.Priority.REAL_TIME, express=True, congestion_control=zenoh.CongestionControl.DROP
        )

    # --- robot -> stack ---------------------------------------------------------------------

    def on_odometry(self, payload: bytes, key: str) -> None:
        try:
            odom = decode_odometry(payload)
        except CdrError as error:
            self.shell.bad_message(key, error)
            return
        if not self.history.push(odom.stamp_s, odom.x, odom.y, odom.yaw):
            self.shell.count("odom_out_of_order")
            return
        self.shell.count("in_odom")
        self.odom_frame = odom.frame_id
        self.newest_odom_s = odom.stamp_s
        if self.pending is not None and self.pending.stamp_s <= odom.stamp_s:
            cloud, self.pending = self.pending, None
            self._publish_cloud(cloud)

    def on_cloud(self, payload: bytes, key: str) -> None:
        try:
            cloud = decode_pointcloud2(payload)
        except CdrError as error:
            self.shell.bad_message(key, error)
            return
        self.shell.count("in_cloud")
        if self.newest_odom_s < cloud.stamp_s <= self.newest_odom_s + ODOM_MAX_GAP_S:
            if self.pending is not None:
                self.shell.count("cloud_superseded")
            self.pending = cloud
            return
        self._publish_cloud(cloud)

    def _publish_cloud(self, cloud: CloudFrame) -> None:
        pose = self.history.pose_at(cloud.stamp_s)
        if pose is None:
            self.shell.count("cloud_no_pose")
            self.shell.report_error(
                f"cloud stamped {cloud.stamp_s:.3f} s has no odometry within {ODOM_MAX_GAP_S} s "
                f"(newest odometry {self.newest_odom_s:.3f} s): dropped"
            )
            return
        points = cloud_to_odom(cloud.points, self.extrinsic, pose)
        header = Header(stamp=cloud.stamp_s, tick=-1, episode=self.shell.episode, frame_id=self.odom_frame or "odom")
        self.shell.publish(self.shell.keys.cloud, PointCloud.from_points(header, points))
        self.shell.count("clouds")

    def on_goal(self, payload: bytes, key: str) -> None:
        try:
            goal = decode_pose_stamped(payload)
        except CdrError as error:
            self.shell.bad_message(key, error)
            return
        if self.odom_frame and goal.frame_id not in ("", self.odom_frame):
            # No TF here: a goal is taken in the odometry frame whatever it says.
            self.shell.report_error(
                f"{key}: goal in frame {goal.frame_id!r} taken as odometry frame {self.odom_frame!r}"
            )
        stamp = goal.stamp_s if goal.stamp_s > 0.0 else time.time()  # `ros2 topic pub` leaves the stamp 0
        self.shell.publish(
            self.shell.keys.goal,
            Goal(
                header=Header(stamp=stamp, frame_id=self.odom_frame or "odom"),
                goal_id=self.next_goal_id,
                x=goal.x,
                y=goal.y,
                tolerance_m=self.goal_tolerance_m,
            ),
        )
        self.next_goal_id += 1
        self.shell.count("goals")

    # --- stack -> robot ---------------------------------------------------------------------

    def stop_robot(self) -> None:
        """On shutdown: a zero Twist (and StopMove) so the robot never coasts on the last command."""
        self._send(0.0, 0.0, 0.0)

    def watch(self, _tick: int, _inputs: dict[str, object]) -> None:
        """No fresh command for COMMAND_TIMEOUT_S: one zero Twist (and StopMove), then silence."""
        if self.watchdog.expired(time.monotonic()):
            self.shell.count("watchdog_stops")
            self._send(0.0, 0.0, 0.0)

    def on_command(self, command: VelocityCommand) -> None:
        self.watchdog.feed(time.monotonic())
        stamp = command.header.stamp
        if stamp < self.command_stamp or not stamp_fresh(time.time() - stamp, self.shell.params.tracker.stale_after_s):
            self.shell.count("stale_commands")  # a replayed, delayed or future-stamped command: stop
            self._send(0.0, 0.0, 0.0)
            return
        self.command_stamp = stamp
        vx, vy, omega = self.limits.clip(command.vx, command.vy, command.omega)
        if (vx, vy, omega) != (command.vx, command.vy, command.omega):
            self.shell.count("clipped")
        self._send(vx, vy, omega)

    def _send(self, vx: float, vy: float, omega: float) -> None:
        self.twist_pub.put(encode_twist(vx, vy, omega))
        self.shell.count("twists")
        if self.sport_pub is None:
            return
        self.next_request_id += 1
        if vx == 0.0 and vy == 0.0 and omega == 0.0:
            self.sport_pub.put(encode_sport_stop(self.next_request_id))
            self.shell.count("sport_stops")
        else:
            self.sport_pub.put(encode_sport_move(vx, vy, omega, self.next_request_id))
            self.shell.count("sport_moves")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--ros-namespace",
        type=parse_key,
        default="",
        help="namespace of the bridge (e.g. /bot1); prefixes every ROS key",
    )
    parser.add_argument("--cloud-key", type=parse_key, default=CLOUD_KEY, help=f"PointCloud2 key (default {CLOUD_KEY})")
    parser.add_argument("--odom-key", type=parse_key, default=ODOM_KEY, help=f"Odometry key (default {ODOM_KEY})")
    parser.add_argument(
        "--goal-key", type=parse_key, default=GOAL_KEY, help=f"PoseStamped goal key (default {GOAL_KEY})"
    )
    parser.add_argument(
        "--cmd-vel-key", type=parse_key, default=CMD_VEL_KEY, help=f"Twist output key (default {CMD_VEL_KEY})"
    )
    parser.add_argument("--sport-api", action="store_true", help="also send Go2 sport Move/StopMove requests")
    parser.add_argument(
        "--sport-key", type=parse_key, default=SPORT_KEY, help=f"sport request key (default {SPORT_KEY})"
    )
    parser.add_argument(
        "--extrinsic",
        type=parse_extrinsic,
        default=GO2_L1_EXTRINSIC,
        help="LiDAR pose in base_link: x,y,z,roll,pitch,yaw [m, rad] (default: the Go2 L1 mount, approximate)",
    )
    parser.add_argument(
        "--base-height",
        type=_finite,
        default=GO2_BASE_HEIGHT_M,
        help=f"base_link above the ground [m] (default {GO2_BASE_HEIGHT_M}, a standing Go2)",
    )
    parser.add_argument("--goal-tolerance", type=_positive, default=0.5, help="tolerance of goals from goal_pose [m]")


def main() -> int:
    return main_for(NAME, __doc__ or "", Ros2Adapter, add_arguments=add_arguments)


if __name__ == "__main__":
    sys.exit(main())
