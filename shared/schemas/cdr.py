"""CDR codecs between ROS 2 messages and plain Python/numpy values, without ROS or Zenoh.

zenoh-bridge-ros2dds carries every ROS 2 message over Zenoh as its raw CDR serialisation:
a 4-byte encapsulation header (``00 01 00 00`` little-endian, ``00 00 00 00`` big-endian)
followed by the body.  The message layer is handled by ``rosbags``' generated CDR
(de)serialisers (typestore ROS 2 Humble, plus the Unitree sport API types defined from
their ``.msg`` text); this module adds the part that matters to the stack:

* ``sensor_msgs/PointCloud2`` -> an (N, 3) float32 array of finite x, y, z points, located
  through the message's ``fields`` list (any offsets, point_step, row_step, FLOAT32 or
  FLOAT64, either ``is_bigendian``), by one strided structured-dtype view of the data
  buffer: no per-point Python loop.
* ``nav_msgs/Odometry`` -> planar pose (x, y, yaw) and body-frame twist (REP-105: the
  twist is expressed in ``child_frame_id``).
* ``geometry_msgs/PoseStamped`` (goals as RViz and Foxglove send them) and
  ``geometry_msgs/Twist`` (``/cmd_vel``).
* ``unitree_api/msg/Request`` for the Go2 sport API: Move (api_id 1008, JSON parameter
  ``{"x": vx, "y": vy, "z": vyaw}``) and StopMove (api_id 1003).

Every malformed payload (truncated, wrong type, missing x/y/z field, inconsistent sizes,
non-finite pose) raises :class:`CdrError` with a one-line reason.  Encoders raise
``ValueError`` for bad arguments (they are the caller's mistake, not the wire's).
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

__all__ = [
    "SPORT_API_MOVE",
    "SPORT_API_STOP_MOVE",
    "CdrError",
    "CloudFrame",
    "GoalFrame",
    "OdomFrame",
    "SportRequest",
    "TwistFrame",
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

SPORT_API_MOVE = 1008  # unitree sport API: Move(vx, vy, vyaw)
SPORT_API_STOP_MOVE = 1003  # unitree sport API: StopMove()

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST = "geometry_msgs/msg/Twist"
SPORT_REQUEST = "unitree_api/msg/Request"

# The unitree_api message definitions (unitree_ros2), which no rosbags store ships.
_UNITREE_API_MSGS = {
    "unitree_api/msg/RequestIdentity": "int64 id\nint64 api_id\n",
    "unitree_api/msg/RequestLease": "int64 id\n",
    "unitree_api/msg/RequestPolicy": "int32 priority\nbool noreply\n",
    "unitree_api/msg/RequestHeader": ("RequestIdentity identity\nRequestLease lease\nRequestPolicy policy\n"),
    "unitree_api/msg/Request": "RequestHeader header\nstring parameter\nuint8[] binary\n",
}

# One private typestore, built once: generated (de)serialisers are cached inside it.
_STORE = get_typestore(Stores.ROS2_HUMBLE)
for _name, _text in _UNITREE_API_MSGS.items():
    _STORE.register(get_types_from_msg(_text, _name))
_T: dict[str, Any] = _STORE.types

# PointField datatype code -> numpy type code for the coordinate fields we accept.
_FLOAT_FIELD_CODES = {7: "f4", 8: "f8"}  # FLOAT32, FLOAT64
_INT32_MAX = 2**31 - 1


class CdrError(ValueError):
    """A payload that is not a valid CDR message of the expected type (one-line reason)."""


@dataclass(frozen=True, slots=True)
class CloudFrame:
    """A LiDAR cloud: finite points only, in the sensor frame ``frame_id``."""

    stamp_s: float  # header stamp [s]
    frame_id: str
    points: np.ndarray  # (N, 3) float32 x, y, z [m]


@dataclass(frozen=True, slots=True)
class OdomFrame:
    """Planar odometry: pose in ``frame_id``, twist in the body frame ``child_frame_id``."""

    stamp_s: float  # [s]
    frame_id: str
    child_frame_id: str
    x: float  # [m]
    y: float  # [m]
    yaw: float  # [rad] in (-pi, pi]
    vx: float  # body-frame forward velocity [m/s]
    vy: float  # body-frame lateral velocity [m/s]
    omega: float  # yaw rate [rad/s]


@dataclass(frozen=True, slots=True)
class GoalFrame:
    """A navigation goal (planar pose) in ``frame_id``."""

    stamp_s: float  # [s]
    frame_id: str
    x: float  # [m]
    y: float  # [m]
    yaw: float  # [rad] in (-pi, pi]


@dataclass(frozen=True, slots=True)
class TwistFrame:
    """A body-frame velocity command."""

    vx: float  # [m/s]
    vy: float  # [m/s]
    omega: float  # [rad/s]


@dataclass(frozen=True, slots=True)
class SportRequest:
    """A decoded ``unitree_api/msg/Request`` (``parameter`` is the raw JSON text)."""

    request_id: int
    api_id: int
    parameter: str
    lease_id: int
    priority: int
    noreply: bool


# ---------------------------------------------------------------- message layer helpers


def _deserialize(payload: bytes | bytearray | memoryview, typename: str) -> Any:
    """Deserialise a CDR payload, turning every failure into a one-line CdrError."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise CdrError(f"{typename}: payload must be bytes, got {type(payload).__name__}")
    try:
        view = payload if isinstance(payload, bytes) else memoryview(payload)
        return _STORE.deserialize_cdr(view, typename)
    except (SerdeError, struct.error, ValueError, IndexError, TypeError, OverflowError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CdrError(f"{typename}: malformed payload ({len(payload)} bytes): {reason}") from exc


def _serialize(message: object, typename: str, *, little_endian: bool = True) -> bytes:
    return bytes(_STORE.serialize_cdr(message, typename, little_endian=little_endian))


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _check_finite(what: str, **values: float) -> None:
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if bad:
        raise ValueError(f"{what}: non-finite argument(s) {bad}")


def _header(stamp_s: float, frame_id: str) -> Any:
    """std_msgs/Header from seconds; nanoseconds rounded, with carry into seconds."""
    if not math.isfinite(stamp_s) or not 0.0 <= stamp_s < _INT32_MAX:
        raise ValueError(f"stamp_s must be finite and in [0, 2^31) s, got {stamp_s!r}")
    if not isinstance(frame_id, str):
        raise ValueError(f"frame_id must be a str, got {type(frame_id).__name__}")
    sec = math.floor(stamp_s)
    nanosec = round((stamp_s - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    stamp = _T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nanosec))
    return _T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def _stamp_s(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _yaw_from_quaternion(q: Any, typename: str) -> float:
    """Yaw (rotation about z) of a quaternion; scale-invariant, so unnormalised input is fine."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    norm2 = x * x + y * y + z * z + w * w
    if not math.isfinite(norm2) or norm2 < 1e-12:
        raise CdrError(f"{typename}: invalid orientation quaternion ({x}, {y}, {z}, {w})")
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def _pose(x: float, y: float, yaw: float) -> Any:
    position = _T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
    orientation = _T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))
    return _T["geometry_msgs/msg/Pose"](position=position, orientation=orientation)


def _twist(vx: float, vy: float, omega: float) -> Any:
    vec = _T["geometry_msgs/msg/Vector3"]
    return _T["geometry_msgs/msg/Twist"](
        linear=vec(x=float(vx), y=float(vy), z=0.0), angular=vec(x=0.0, y=0.0, z=float(omega))
    )


# ---------------------------------------------------------------------------- PointCloud2


def decode_pointcloud2(payload: bytes | bytearray | memoryview) -> CloudFrame:
    """Decode a PointCloud2 into its finite x, y, z points (float32, sensor frame).

    The x, y and z fields are found by name in ``fields``; any other field (intensity,
    ring, time, ...) is skipped by the strided view.  Points with a NaN or infinite
    coordinate are dropped whatever ``is_dense`` claims.  An empty cloud (width or height
    0) decodes to a (0, 3) array even without fields.
    """
    msg = _deserialize(payload, POINTCLOUD2)
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    data: np.ndarray = msg.data
    stamp_s, frame_id = _stamp_s(msg.header), str(msg.header.frame_id)
    if height * width == 0:
        return CloudFrame(stamp_s, frame_id, np.empty((0, 3), dtype=np.float32))

    if point_step <= 0 or width * point_step > row_step:
        raise CdrError(f"{POINTCLOUD2}: width*point_step ({width}*{point_step}) exceeds row_step {row_step}")
    if data.size != height * row_step:
        raise CdrError(f"{POINTCLOUD2}: data has {data.size} bytes, height*row_step is {height * row_step}")
    fields = {str(f.name): f for f in msg.fields}
    order = ">" if msg.is_bigendian else "<"
    formats, offsets = [], []
    for name in ("x", "y", "z"):
        field = fields.get(name)
        if field is None:
            raise CdrError(f"{POINTCLOUD2}: no '{name}' field (fields: {sorted(fields)})")
        code = _FLOAT_FIELD_CODES.get(int(field.datatype))
        if code is None:
            raise CdrError(
                f"{POINTCLOUD2}: field '{name}' has datatype {field.datatype}, expected FLOAT32 (7) or FLOAT64 (8)"
            )
        if int(field.count) < 1 or int(field.offset) + int(code[1]) > point_step:
            raise CdrError(
                f"{POINTCLOUD2}: field '{name}' (offset {field.offset}, count {field.count}) "
                f"does not fit point_step {point_step}"
            )
        formats.append(order + code)
        offsets.append(int(field.offset))

    point_dtype = np.dtype({"names": ["x", "y", "z"], "formats": formats, "offsets": offsets, "itemsize": point_step})
    # One strided view over the raw bytes: rows may be padded (row_step > width*point_step).
    view = np.ndarray(shape=(height, width), dtype=point_dtype, buffer=data, strides=(row_step, point_step))
    points = np.empty((height * width, 3), dtype=np.float32)
    grid = points.reshape(height, width, 3)
    for column, name in enumerate(("x", "y", "z")):
        grid[:, :, column] = view[name]
    return CloudFrame(stamp_s, frame_id, _finite_rows(points))


def _finite_rows(points: np.ndarray) -> np.ndarray:
    """Drop the rows of an (N, 3) float32 array that hold a NaN or inf.

    Boolean row indexing of an (N, 3) array is ~20x slower than indexing whole 12-byte
    rows viewed as one opaque item, so rows are selected through that view.
    """
    if np.isfinite(points).all():
        return points
    keep = np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])
    rows = points.view(np.dtype((np.void, points.itemsize * 3))).reshape(-1)
    return rows[keep].view(np.float32).reshape(-1, 3)


def _cloud_layout(extra_fields: bool) -> list[tuple[str, int, int, str]]:
    """(name, offset, PointField datatype, numpy code) for the clouds we encode.

    Plain: x, y, z float32 padded to 16 bytes (the common PCL layout).  With extras:
    intensity float32, ring uint16 and time float32 at an unaligned offset 18, a 24-byte
    point: the awkward layout the decoder must cope with.
    """
    layout = [("x", 0, 7, "f4"), ("y", 4, 7, "f4"), ("z", 8, 7, "f4")]
    if extra_fields:
        layout += [("intensity", 12, 7, "f4"), ("ring", 16, 4, "u2"), ("time", 18, 7, "f4")]
    return layout


def encode_pointcloud2(
    points: np.ndarray,
    stamp_s: float,
    frame_id: str,
    extra_fields: bool = False,
    big_endian: bool = False,
) -> bytes:
    """Encode an (N, 3) array as an unordered (height 1) PointCloud2, for the simulator and tests.

    ``extra_fields`` adds intensity, ring and time fields with synthetic values;
    ``big_endian`` sets ``is_bigendian`` and writes both the point data and the CDR body
    big-endian.  ``is_dense`` is true iff every point is finite.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"points must be a numeric (N, 3) array, got shape {pts.shape} {pts.dtype}")
    header = _header(stamp_s, frame_id)
    layout = _cloud_layout(extra_fields)
    point_step = 24 if extra_fields else 16
    order = ">" if big_endian else "<"
    point_dtype = np.dtype(
        {
            "names": [name for name, *_ in layout],
            "formats": [order + code for *_, code in layout],
            "offsets": [offset for _, offset, *_ in layout],
            "itemsize": point_step,
        }
    )
    n = pts.shape[0]
    cloud = np.zeros(n, dtype=point_dtype)
    cloud["x"], cloud["y"], cloud["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if extra_fields:
        index = np.arange(n)
        cloud["intensity"] = (index % 256).astype(np.float32)
        cloud["ring"] = index % 16
        cloud["time"] = index.astype(np.float32) * 1e-5  # [s] since the scan start
    field_cls = _T["sensor_msgs/msg/PointField"]
    msg = _T[POINTCLOUD2](
        header=header,
        height=1,
        width=n,
        fields=[field_cls(name=nm, offset=off, datatype=dt, count=1) for nm, off, dt, _ in layout],
        is_bigendian=big_endian,
        point_step=point_step,
        row_step=n * point_step,
        data=cloud.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(pts).all()),
    )
    return _serialize(msg, POINTCLOUD2, little_endian=not big_endian)


# ------------------------------------------------------------------ Odometry, goals, twist


def decode_odometry(payload: bytes | bytearray | memoryview) -> OdomFrame:
    """Decode nav_msgs/Odometry to a planar pose and the body-frame twist (REP-105)."""
    msg = _deserialize(payload, ODOMETRY)
    pos, lin, ang = msg.pose.pose.position, msg.twist.twist.linear, msg.twist.twist.angular
    x, y, vx, vy, omega = float(pos.x), float(pos.y), float(lin.x), float(lin.y), float(ang.z)
    if not _finite(x, y, vx, vy, omega):
        raise CdrError(f"{ODOMETRY}: non-finite pose or twist ({x}, {y}, {vx}, {vy}, {omega})")
    return OdomFrame(
        stamp_s=_stamp_s(msg.header),
        frame_id=str(msg.header.frame_id),
        child_frame_id=str(msg.child_frame_id),
        x=x,
        y=y,
        yaw=_yaw_from_quaternion(msg.pose.pose.orientation, ODOMETRY),
        vx=vx,
        vy=vy,
        omega=omega,
    )


def encode_odometry(
    x: float,
    y: float,
    yaw: float,
    vx: float,
    vy: float,
    omega: float,
    *,
    stamp_s: float,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> bytes:
    """Encode a planar nav_msgs/Odometry (z 0, zero covariances; twist in the body frame)."""
    _check_finite(ODOMETRY, x=x, y=y, yaw=yaw, vx=vx, vy=vy, omega=omega)
    zeros36 = np.zeros(36, dtype=np.float64)
    msg = _T[ODOMETRY](
        header=_header(stamp_s, frame_id),
        child_frame_id=child_frame_id,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(x, y, yaw), covariance=zeros36),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(vx, vy, omega), covariance=zeros36.copy()),
    )
    return _serialize(msg, ODOMETRY)


def decode_pose_stamped(payload: bytes | bytearray | memoryview) -> GoalFrame:
    """Decode geometry_msgs/PoseStamped (an RViz or Foxglove goal) to a planar goal."""
    msg = _deserialize(payload, POSE_STAMPED)
    x, y = float(msg.pose.position.x), float(msg.pose.position.y)
    if not _finite(x, y):
        raise CdrError(f"{POSE_STAMPED}: non-finite position ({x}, {y})")
    yaw = _yaw_from_quaternion(msg.pose.orientation, POSE_STAMPED)
    return GoalFrame(_stamp_s(msg.header), str(msg.header.frame_id), x, y, yaw)


def encode_pose_stamped(x: float, y: float, yaw: float, *, stamp_s: float, frame_id: str = "map") -> bytes:
    """Encode a planar geometry_msgs/PoseStamped (z 0, rotation about z only)."""
    _check_finite(POSE_STAMPED, x=x, y=y, yaw=yaw)
    msg = _T[POSE_STAMPED](header=_header(stamp_s, frame_id), pose=_pose(x, y, yaw))
    return _serialize(msg, POSE_STAMPED)


def encode_twist(vx: float, vy: float, omega: float) -> bytes:
    """Encode a geometry_msgs/Twist for ``/cmd_vel`` (linear x, y and angular z; rest 0)."""
    _check_finite(TWIST, vx=vx, vy=vy, omega=omega)
    return _serialize(_twist(vx, vy, omega), TWIST)


def decode_twist(payload: bytes | bytearray | memoryview) -> TwistFrame:
    """Decode a geometry_msgs/Twist to its planar components (linear x, y; angular z)."""
    msg = _deserialize(payload, TWIST)
    vx, vy, omega = float(msg.linear.x), float(msg.linear.y), float(msg.angular.z)
    if not _finite(vx, vy, omega):
        raise CdrError(f"{TWIST}: non-finite velocity ({vx}, {vy}, {omega})")
    return TwistFrame(vx, vy, omega)


# ------------------------------------------------------------------------ Go2 sport API


def _sport_request(api_id: int, parameter: str, request_id: int) -> bytes:
    if not isinstance(request_id, int) or not -(2**63) <= request_id < 2**63:
        raise ValueError(f"request_id must be an int64, got {request_id!r}")
    header = _T["unitree_api/msg/RequestHeader"](
        identity=_T["unitree_api/msg/RequestIdentity"](id=request_id, api_id=api_id),
        lease=_T["unitree_api/msg/RequestLease"](id=0),
        policy=_T["unitree_api/msg/RequestPolicy"](priority=0, noreply=False),
    )
    msg = _T[SPORT_REQUEST](header=header, parameter=parameter, binary=np.empty(0, dtype=np.uint8))
    return _serialize(msg, SPORT_REQUEST)


def encode_sport_move(vx: float, vy: float, vyaw: float, request_id: int) -> bytes:
    """Encode a Go2 sport Move request (api_id 1008): body-frame vx, vy [m/s], vyaw [rad/s]."""
    _check_finite("sport Move", vx=vx, vy=vy, vyaw=vyaw)
    parameter = json.dumps({"x": float(vx), "y": float(vy), "z": float(vyaw)}, separators=(",", ":"))
    return _sport_request(SPORT_API_MOVE, parameter, request_id)


def encode_sport_stop(request_id: int) -> bytes:
    """Encode a Go2 sport StopMove request (api_id 1003, empty parameter)."""
    return _sport_request(SPORT_API_STOP_MOVE, "", request_id)


def decode_sport_request(payload: bytes | bytearray | memoryview) -> SportRequest:
    """Decode a ``unitree_api/msg/Request`` (for tests and for a Twist-to-sport bridge)."""
    msg = _deserialize(payload, SPORT_REQUEST)
    header = msg.header
    return SportRequest(
        request_id=int(header.identity.id),
        api_id=int(header.identity.api_id),
        parameter=str(msg.parameter),
        lease_id=int(header.lease.id),
        priority=int(header.policy.priority),
        noreply=bool(header.policy.noreply),
    )
