"""odom_bridge service: robot odometry in, ``<ns>/odom/pose`` out, one message per odometry message.

Sources: ``sim`` (the simulator's ``<ns>/odom/raw`` Pose2D) or ``go2`` (nav_msgs/Odometry CDR on
the key zenoh-bridge-ros2dds maps ``/utlidar/robot_odom`` to).
"""

from __future__ import annotations

import argparse
import sys

from shared.geometry import wrap_angle
from shared.runtime.service import ServiceShell, main_for
from shared.schemas import Header, Pose2D
from shared.schemas.cdr import CdrError, decode_odometry
from shared.schemas.keys import ODOM_KEY, ros_key


def normalized(raw: Pose2D) -> Pose2D:
    return raw.model_copy(
        update={"psi": wrap_angle(raw.psi), "header": raw.header.model_copy(update={"frame_id": "odom"})}
    )


def build(shell: ServiceShell) -> None:
    source = shell.options.extra.get("source", "sim")
    if source == "sim":
        shell.input(
            "odom", shell.keys.odom_raw, Pose2D, on_message=lambda raw: shell.publish(shell.keys.pose, normalized(raw))
        )
        return
    extra = shell.options.extra
    key = ros_key(extra.get("ros_namespace") or "", extra.get("odom_key") or ODOM_KEY)

    def on_cdr(sample_payload: bytes, key_expr: str) -> None:
        try:
            frame = decode_odometry(sample_payload)
        except CdrError as error:
            shell.bad_message(key_expr, error)
            return
        pose = Pose2D(
            header=Header(stamp=frame.stamp_s, frame_id="odom"),
            x=frame.x,
            y=frame.y,
            psi=wrap_angle(frame.yaw),
            vx=frame.vx,
            vy=frame.vy,
            omega=frame.omega,
        )
        shell.count("in_odom")
        shell.publish(shell.keys.pose, pose)

    shell.subscribe_raw(key, on_cdr)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", choices=("sim", "go2"), default="sim", help="odometry source")
    parser.add_argument("--odom-key", help="Zenoh key of the CDR odometry (go2 source; default utlidar/robot_odom)")
    parser.add_argument("--ros-namespace", default="", help="namespace of zenoh-bridge-ros2dds, prefixes --odom-key")


def main() -> int:
    return main_for("odom_bridge", __doc__ or "", build, add_arguments=add_arguments)


if __name__ == "__main__":
    sys.exit(main())
