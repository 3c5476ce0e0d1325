"""Go2 / ROS 2 adapters: CDR codecs (``cdr``) and LiDAR-to-odom frame handling (``frames``).

Pure modules with no Zenoh: the service shells feed them the raw CDR payloads that
zenoh-bridge-ros2dds routes (``sample.payload.to_bytes()``; see deploy/go2/).
"""

from services.ros2_adapter.cdr import (
    CdrError,
    CloudFrame,
    GoalFrame,
    OdomFrame,
    SportRequest,
    TwistFrame,
    decode_odometry,
    decode_pointcloud2,
    decode_pose_stamped,
    decode_sport_request,
    decode_twist,
    encode_odometry,
    encode_pointcloud2,
    encode_pose_stamped,
    encode_sport_move,
    encode_sport_stop,
    encode_twist,
)
from services.ros2_adapter.frames import GO2_L1_EXTRINSIC, PoseHistory, SensorExtrinsic, cloud_to_odom

__all__ = [
    "GO2_L1_EXTRINSIC",
    "CdrError",
    "CloudFrame",
    "GoalFrame",
    "OdomFrame",
    "PoseHistory",
    "SensorExtrinsic",
    "SportRequest",
    "TwistFrame",
    "cloud_to_odom",
    "decode_odometry",
    "decode_pointcloud2",
    "decode_pose_stamped",
    "decode_sport_request",
    "decode_twist",
    "encode_odometry",
    "encode_pointcloud2",
    "encode_pose_stamped",
    "encode_sport_move",
    "encode_sport_stop",
    "encode_twist",
]
