"""CDR codecs against rosbags' own (de)serialisation and hand-packed bytes.

Messages are built here with a separate rosbags typestore (and the unitree_api types
defined again from their .msg text), so the adapter's field mapping is checked against
an independent construction both ways; Twist is also checked against struct-packed bytes.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from shared.schemas import cdr
from shared.schemas.cdr import CdrError

STORE = get_typestore(Stores.ROS2_HUMBLE)
for _name, _text in {
    "unitree_api/msg/RequestIdentity": "int64 id\nint64 api_id\n",
    "unitree_api/msg/RequestLease": "int64 id\n",
    "unitree_api/msg/RequestPolicy": "int32 priority\nbool noreply\n",
    "unitree_api/msg/RequestHeader": "RequestIdentity identity\nRequestLease lease\nRequestPolicy policy\n",
    "unitree_api/msg/Request": "RequestHeader header\nstring parameter\nuint8[] binary\n",
}.items():
    STORE.register(get_types_from_msg(_text, _name))
T = STORE.types
PC2 = "sensor_msgs/msg/PointCloud2"
FLOAT32, FLOAT64, UINT16, UINT8 = 7, 8, 4, 2
NP_CODE = {FLOAT32: "f4", FLOAT64: "f8", UINT16: "u2", UINT8: "u1"}


def header(sec: int, nanosec: int, frame_id: str):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id)


def ser(msg, typename: str, little_endian: bool = True) -> bytes:
    return bytes(STORE.serialize_cdr(msg, typename, little_endian=little_endian))


def make_cloud(
    xyz: np.ndarray,
    layout: dict[str, tuple[int, int]],
    *,
    point_step: int,
    height: int = 1,
    row_pad: int = 0,
    big_endian: bool = False,
    cdr_little_endian: bool = True,
) -> bytes:
    """Serialise a PointCloud2 with the given {name: (offset, datatype)} layout via rosbags."""
    n = xyz.shape[0]
    assert n % height == 0
    width = n // height
    order = ">" if big_endian else "<"
    dtype = np.dtype(
        {
            "names": list(layout),
            "formats": [order + NP_CODE[dt] for _, dt in layout.values()],
            "offsets": [off for off, _ in layout.values()],
            "itemsize": point_step,
        }
    )
    pts = np.zeros(n, dtype=dtype)
    for i, name in enumerate("xyz"):
        pts[name] = xyz[:, i]
    for name in layout:
        if name not in "xyz":
            pts[name] = np.arange(n) % 7  # filler that must never show up in x, y, z
    rows = pts.view(np.uint8).reshape(height, width * point_step)
    data = np.concatenate([rows, np.full((height, row_pad), 0xAB, dtype=np.uint8)], axis=1)
    fields = [
        T["sensor_msgs/msg/PointField"](name=name, offset=off, datatype=dt, count=1)
        for name, (off, dt) in layout.items()
    ]
    msg = T[PC2](
        header=header(42, 500_000_000, "utlidar_lidar"),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=big_endian,
        point_step=point_step,
        row_step=width * point_step + row_pad,
        data=data.reshape(-1),
        is_dense=bool(np.isfinite(xyz).all()),
    )
    return ser(msg, PC2, cdr_little_endian)


def random_xyz(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-20.0, 20.0, size=(n, 3))


# ---------------------------------------------------------------------------- PointCloud2

LIDAR_LAYOUT = {  # intensity first, odd offsets, a 27-byte point
    "intensity": (0, FLOAT32),
    "x": (4, FLOAT32),
    "y": (8, FLOAT32),
    "z": (12, FLOAT32),
    "ring": (16, UINT16),
    "time": (18, FLOAT64),
    "tag": (26, UINT8),
}


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("coord", [FLOAT32, FLOAT64])
def test_cloud_any_layout_endianness_and_width(big_endian: bool, coord: int) -> None:
    size = 4 if coord == FLOAT32 else 8
    layout = {"time": (0, FLOAT64), "z": (9, coord), "ring": (9 + size, UINT16)}
    layout |= {"x": (11 + size, coord), "y": (11 + 2 * size, coord)}
    xyz = random_xyz(60)
    payload = make_cloud(
        xyz,
        layout,
        point_step=11 + 3 * size + 3,
        height=4,
        row_pad=5,
        big_endian=big_endian,
        cdr_little_endian=not big_endian,
    )
    frame = cdr.decode_pointcloud2(payload)
    assert frame.points.dtype == np.float32 and frame.points.shape == (60, 3)
    np.testing.assert_array_equal(frame.points, xyz.astype(np.float32))
    assert frame.frame_id == "utlidar_lidar"
    assert frame.stamp_s == pytest.approx(42.5, abs=1e-9)


def test_cloud_with_intensity_ring_time_fields() -> None:
    xyz = random_xyz(100, seed=1)
    frame = cdr.decode_pointcloud2(make_cloud(xyz, LIDAR_LAYOUT, point_step=27))
    np.testing.assert_array_equal(frame.points, xyz.astype(np.float32))


def test_non_dense_cloud_drops_nan_and_inf_points() -> None:
    xyz = random_xyz(50, seed=2)
    xyz[[3, 10, 11]] = np.nan
    xyz[20, 1] = np.inf
    xyz[21, 2] = -np.inf
    xyz[30, 0] = np.nan
    frame = cdr.decode_pointcloud2(make_cloud(xyz, LIDAR_LAYOUT, point_step=27, height=5, row_pad=3))
    keep = np.isfinite(xyz).all(axis=1)
    assert keep.sum() == 44
    np.testing.assert_array_equal(frame.points, xyz[keep].astype(np.float32))


def test_cloud_all_points_invalid_and_empty_cloud() -> None:
    xyz = np.full((8, 3), np.nan)
    assert cdr.decode_pointcloud2(make_cloud(xyz, LIDAR_LAYOUT, point_step=27)).points.shape == (0, 3)
    empty = T[PC2](
        header=header(1, 0, "utlidar_lidar"),
        height=1,
        width=0,
        fields=[],
        is_bigendian=False,
        point_step=0,
        row_step=0,
        data=np.empty(0, np.uint8),
        is_dense=True,
    )
    frame = cdr.decode_pointcloud2(ser(empty, PC2))
    assert frame.points.shape == (0, 3) and frame.stamp_s == 1.0


@pytest.mark.parametrize("extra_fields", [False, True])
@pytest.mark.parametrize("big_endian", [False, True])
def test_encode_pointcloud2_read_back_by_rosbags(extra_fields: bool, big_endian: bool) -> None:
    xyz = random_xyz(33, seed=3).astype(np.float32)
    xyz[5] = np.nan
    payload = cdr.encode_pointcloud2(xyz, 7.25, "lidar", extra_fields=extra_fields, big_endian=big_endian)
    assert payload[:4] == (b"\x00\x00\x00\x00" if big_endian else b"\x00\x01\x00\x00")
    msg = STORE.deserialize_cdr(payload, PC2)
    names = [f.name for f in msg.fields]
    assert names == (["x", "y", "z", "intensity", "ring", "time"] if extra_fields else ["x", "y", "z"])
    assert msg.is_bigendian == big_endian and msg.is_dense is False
    assert (msg.height, msg.width, msg.row_step) == (1, 33, 33 * msg.point_step)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (7, 250_000_000, "lidar")
    offsets = {f.name: f.offset for f in msg.fields}
    order = ">" if big_endian else "<"
    for i, name in enumerate("xyz"):
        col = np.ndarray((33,), order + "f4", msg.data, offsets[name], (msg.point_step,))
        np.testing.assert_array_equal(col, xyz[:, i])
    back = cdr.decode_pointcloud2(payload)
    np.testing.assert_array_equal(back.points, np.delete(xyz, 5, axis=0))


# --------------------------------------------------------------------- Odometry and poses


def quaternion(roll: float, pitch: float, yaw: float, scale: float = 1.0):
    qx, qy, qz, qw = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat() * scale
    return T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)


def rosbags_odometry(x, y, q, vx, vy, omega, sec=3, nanosec=250_000_000):
    vec = T["geometry_msgs/msg/Vector3"]
    return T["nav_msgs/msg/Odometry"](
        header=header(sec, nanosec, "odom"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=q),
            covariance=np.zeros(36),
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=vec(x=vx, y=vy, z=0.0), angular=vec(x=0.0, y=0.0, z=omega)),
            covariance=np.zeros(36),
        ),
    )


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5, math.pi - 1e-6, 3.0])
def test_decode_odometry_yaw_from_tilted_unnormalised_quaternion(yaw: float) -> None:
    q = quaternion(0.1, -0.2, yaw, scale=3.0)  # a tilted body, quaternion not unit
    msg = rosbags_odometry(1.5, -2.0, q, 0.4, -0.1, 0.3)
    odom = cdr.decode_odometry(ser(msg, "nav_msgs/msg/Odometry"))
    expected_yaw = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_euler("ZYX")[0]
    assert odom.yaw == pytest.approx(expected_yaw, abs=1e-9)
    assert (odom.x, odom.y, odom.vx, odom.vy, odom.omega) == (1.5, -2.0, 0.4, -0.1, 0.3)
    assert (odom.frame_id, odom.child_frame_id, odom.stamp_s) == ("odom", "base_link", 3.25)


def test_encode_odometry_matches_rosbags_bytes() -> None:
    yaw = 2.0
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    expected = ser(rosbags_odometry(1.5, -2.0, q, 0.4, -0.1, 0.3), "nav_msgs/msg/Odometry")
    got = cdr.encode_odometry(1.5, -2.0, yaw, 0.4, -0.1, 0.3, stamp_s=3.25)
    assert got == expected


def test_pose_stamped_both_ways() -> None:
    msg = T["geometry_msgs/msg/PoseStamped"](
        header=header(10, 1, "map"),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=4.0, y=-1.0, z=0.2), orientation=quaternion(0, 0, -1.2)
        ),
    )
    goal = cdr.decode_pose_stamped(ser(msg, "geometry_msgs/msg/PoseStamped"))
    assert (goal.x, goal.y, goal.frame_id) == (4.0, -1.0, "map")
    assert goal.yaw == pytest.approx(-1.2, abs=1e-12)
    assert goal.stamp_s == pytest.approx(10.000000001, abs=1e-12)
    back = STORE.deserialize_cdr(
        cdr.encode_pose_stamped(4.0, -1.0, -1.2, stamp_s=10.5), "geometry_msgs/msg/PoseStamped"
    )
    assert (back.pose.position.x, back.pose.position.y, back.header.stamp.nanosec) == (4.0, -1.0, 500_000_000)
    assert back.header.frame_id == "map"
    assert Rotation.from_quat(
        [back.pose.orientation.x, back.pose.orientation.y, back.pose.orientation.z, back.pose.orientation.w]
    ).as_euler("ZYX")[0] == pytest.approx(-1.2)


def test_stamp_rounding_carries_into_seconds() -> None:
    msg = STORE.deserialize_cdr(cdr.encode_pose_stamped(0, 0, 0, stamp_s=5.9999999999), "geometry_msgs/msg/PoseStamped")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (6, 0)


def test_twist_against_hand_packed_bytes() -> None:
    got = cdr.encode_twist(0.5, -0.25, 0.75)
    assert got == b"\x00\x01\x00\x00" + struct.pack("<6d", 0.5, -0.25, 0.0, 0.0, 0.0, 0.75)
    big = b"\x00\x00\x00\x00" + struct.pack(">6d", 0.1, 0.2, 9.0, 9.0, 9.0, -0.3)
    assert cdr.decode_twist(big) == cdr.TwistFrame(0.1, 0.2, -0.3)
    assert cdr.decode_twist(got) == cdr.TwistFrame(0.5, -0.25, 0.75)


# ------------------------------------------------------------------------ Go2 sport API


def rosbags_request(request_id: int, api_id: int, parameter: str) -> bytes:
    hdr = T["unitree_api/msg/RequestHeader"](
        identity=T["unitree_api/msg/RequestIdentity"](id=request_id, api_id=api_id),
        lease=T["unitree_api/msg/RequestLease"](id=0),
        policy=T["unitree_api/msg/RequestPolicy"](priority=0, noreply=False),
    )
    msg = T["unitree_api/msg/Request"](header=hdr, parameter=parameter, binary=np.empty(0, np.uint8))
    return ser(msg, "unitree_api/msg/Request")


def test_sport_move_and_stop() -> None:
    move = cdr.encode_sport_move(0.6, -0.2, 0.5, request_id=12345678901)
    msg = STORE.deserialize_cdr(move, "unitree_api/msg/Request")
    assert (msg.header.identity.id, msg.header.identity.api_id) == (12345678901, 1008)
    assert json.loads(msg.parameter) == {"x": 0.6, "y": -0.2, "z": 0.5}
    assert len(msg.binary) == 0
    assert move == rosbags_request(12345678901, 1008, msg.parameter)

    stop = cdr.encode_sport_stop(request_id=7)
    assert stop == rosbags_request(7, 1003, "")
    decoded = cdr.decode_sport_request(rosbags_request(9, 1003, ""))
    assert decoded == cdr.SportRequest(9, 1003, "", 0, 0, False)


# ------------------------------------------------------------------- malformed payloads


def odom_payload() -> bytes:
    return cdr.encode_odometry(1, 2, 0.5, 0, 0, 0, stamp_s=1.0)


def cloud_with(**overrides) -> bytes:
    xyz = random_xyz(10)
    base = STORE.deserialize_cdr(make_cloud(xyz, LIDAR_LAYOUT, point_step=27), PC2)
    fields = dict(
        header=base.header,
        height=1,
        width=10,
        fields=base.fields,
        is_bigendian=False,
        point_step=27,
        row_step=270,
        data=base.data,
        is_dense=True,
    )
    fields.update(overrides)
    return ser(T[PC2](**fields), PC2)


def point_fields(**datatypes: int) -> list:
    layout = {name: (off, dt) for name, (off, dt) in LIDAR_LAYOUT.items() if name in "xyz"}
    layout |= {name: (layout[name][0], dt) for name, dt in datatypes.items()}
    return [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, (o, d) in layout.items()]


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (cloud_with(fields=point_fields()[:2]), "no 'z' field"),
        (cloud_with(fields=point_fields(x=UINT16)), "datatype"),
        (cloud_with(row_step=260), "exceeds row_step"),
        (cloud_with(height=2), r"height\*row_step"),
        (cloud_with(point_step=14, row_step=140, data=np.zeros(140, np.uint8)), "does not fit"),
        (b"", "malformed"),
        (b"\x07\x07\x00\x00" + bytes(64), "malformed"),
    ],
    ids=["no-z", "int-x", "row-step", "data-size", "field-past-point", "empty", "bad-encapsulation"],
)
def test_bad_clouds_raise_cdr_error(payload: bytes, reason: str) -> None:
    with pytest.raises(CdrError, match=reason):
        cdr.decode_pointcloud2(payload)


def test_truncated_payloads_raise_cdr_error() -> None:
    cloud = cdr.encode_pointcloud2(random_xyz(20), 1.0, "lidar", extra_fields=True)
    payloads = {
        cdr.decode_pointcloud2: cloud,
        cdr.decode_odometry: odom_payload(),
        cdr.decode_pose_stamped: cdr.encode_pose_stamped(1, 2, 3, stamp_s=1.0),
        cdr.decode_twist: cdr.encode_twist(1, 2, 3),
        cdr.decode_sport_request: cdr.encode_sport_move(1, 0, 0, request_id=1),
    }
    for decode, payload in payloads.items():
        for cut in range(0, len(payload) - 4, max(1, len(payload) // 97)):
            with pytest.raises(CdrError):
                decode(payload[:cut])


def test_wrong_message_type_and_bad_values_raise_cdr_error() -> None:
    with pytest.raises(CdrError):
        cdr.decode_pointcloud2(odom_payload())
    with pytest.raises(CdrError):
        cdr.decode_odometry(cdr.encode_twist(1, 2, 3))
    with pytest.raises(CdrError):
        cdr.decode_twist(odom_payload())
    with pytest.raises(CdrError, match="quaternion"):
        zero_q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=0.0)
        cdr.decode_odometry(ser(rosbags_odometry(0.0, 0.0, zero_q, 0.0, 0.0, 0.0), "nav_msgs/msg/Odometry"))
    with pytest.raises(CdrError, match="non-finite"):
        cdr.decode_odometry(
            ser(rosbags_odometry(math.nan, 0.0, quaternion(0, 0, 0), 0.0, 0.0, 0.0), "nav_msgs/msg/Odometry")
        )
    with pytest.raises(CdrError, match="bytes"):
        cdr.decode_twist("not bytes")  # type: ignore[arg-type]


DECODERS = [
    cdr.decode_pointcloud2,
    cdr.decode_odometry,
    cdr.decode_pose_stamped,
    cdr.decode_twist,
    cdr.decode_sport_request,
]


@settings(max_examples=150, deadline=None)
@given(body=st.binary(max_size=400), little=st.booleans(), which=st.sampled_from(DECODERS))
def test_garbage_never_crashes(body: bytes, little: bool, which) -> None:
    try:
        which((b"\x00\x01\x00\x00" if little else b"\x00\x00\x00\x00") + body)
    except CdrError as exc:
        assert "\n" not in str(exc)


def test_encoders_reject_bad_arguments() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        cdr.encode_pointcloud2(np.zeros((4, 2)), 1.0, "lidar")
    with pytest.raises(ValueError, match="stamp_s"):
        cdr.encode_pose_stamped(0, 0, 0, stamp_s=-1.0)
    with pytest.raises(ValueError, match="non-finite"):
        cdr.encode_twist(math.nan, 0, 0)
    with pytest.raises(ValueError, match="non-finite"):
        cdr.encode_sport_move(0, math.inf, 0, request_id=1)
    with pytest.raises(ValueError, match="int64"):
        cdr.encode_sport_stop(request_id=2**63)
