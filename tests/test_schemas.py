"""Codec round trips and rejections for every message model."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.schemas import (
    Goal,
    Header,
    MessageError,
    MpcPlan,
    OccupancyGridMsg,
    PointCloud,
    Pose2D,
    StackKeys,
    VelocityCommand,
    decode,
    encode,
)
from shared.schemas.messages import array_to_bytes

finite = st.floats(allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=50, deadline=None)
@given(x=finite, y=finite, psi=finite, tick=st.integers(-1, 10**6), episode=st.integers(0, 10**6))
def test_pose_round_trip(x: float, y: float, psi: float, tick: int, episode: int) -> None:
    pose = Pose2D(header=Header(stamp=1.5, tick=tick, episode=episode), x=x, y=y, psi=psi, vx=0.1)
    assert decode(encode(pose), Pose2D) == pose


@settings(max_examples=25, deadline=None)
@given(n=st.integers(0, 300), seed=st.integers(0, 2**31))
def test_cloud_round_trip_keeps_float32_bytes(n: int, seed: int) -> None:
    points = np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)
    cloud = PointCloud.from_points(Header(stamp=0.0), points)
    back = decode(encode(cloud), PointCloud)
    np.testing.assert_array_equal(back.points, points)


def test_cloud_rejects_nan_and_wrong_size() -> None:
    points = np.zeros((4, 3), dtype=np.float32)
    points[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        PointCloud(header=Header(stamp=0.0), count=4, data=array_to_bytes(points))
    payload = msgpack.packb({"v": 1, "header": {"stamp": 0.0}, "count": 5, "data": b"\x00" * 12})
    with pytest.raises(MessageError, match="nav/sensors/cloud.*bytes"):
        decode(payload, PointCloud, "nav/sensors/cloud")


def test_grid_round_trip_and_range_check() -> None:
    prob = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    grid = OccupancyGridMsg(
        header=Header(stamp=0.0),
        origin_x=-1.0,
        origin_y=2.0,
        resolution=0.25,
        width=4,
        height=3,
        data=array_to_bytes(prob),
    )
    np.testing.assert_array_equal(decode(encode(grid), OccupancyGridMsg).prob, prob)
    with pytest.raises(ValueError, match="outside"):
        OccupancyGridMsg(
            header=Header(stamp=0.0),
            origin_x=0,
            origin_y=0,
            resolution=1,
            width=4,
            height=3,
            data=array_to_bytes(prob * 2),
        )


def test_plan_round_trip() -> None:
    plan = MpcPlan(
        header=Header(stamp=0.1, tick=2),
        dt=0.1,
        states=[(0, 0, 0), (0.1, 0, 0)],
        controls=[(1, 0, 0)],
        solve_ms=4.2,
        iterations=7,
        status="Solve_Succeeded",
        cost=3.0,
        success=True,
    )
    assert decode(encode(plan), MpcPlan) == plan


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1garbage", "not msgpack"),
        (msgpack.packb([1, 2, 3]), "expected a map"),
        (msgpack.packb({"v": 99, "header": {"stamp": 0}, "x": 0, "y": 0, "psi": 0}), "schema version 99"),
        (msgpack.packb({"header": {"stamp": 0}, "x": 0, "y": 0, "psi": 0}), "schema version None"),
        (msgpack.packb({"v": 1, "header": {"stamp": 0}, "x": "a", "y": 0, "psi": 0}), "invalid x"),
        (msgpack.packb({"v": 1, "header": {"stamp": 0}, "x": math.inf, "y": 0, "psi": 0}), "invalid x"),
        (msgpack.packb({"v": 1, "header": {"stamp": 0}, "x": 0, "y": 0, "psi": 0, "extra": 1}), "extra"),
        (b"", "not msgpack"),
    ],
)
def test_decode_rejections_name_key_and_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(MessageError) as raised:
        decode(payload, Pose2D, "nav/odom/pose")
    assert raised.value.key == "nav/odom/pose"
    assert reason in str(raised.value)


def test_wrong_model_is_rejected() -> None:
    command = VelocityCommand(header=Header(stamp=0.0), vx=0.0, vy=0.0, omega=0.0)
    with pytest.raises(MessageError):
        decode(encode(command), Goal)


def test_keys_are_namespaced() -> None:
    keys = StackKeys("farm/w1/0")
    assert keys.cloud == "farm/w1/0/sensors/cloud"
    assert keys.alive("mpc") == "farm/w1/0/alive/mpc"
    assert StackKeys().pose == "nav/odom/pose"
    for bad in ("", "/nav", "nav/*", "na v", "nav/**"):
        with pytest.raises(ValueError):
            StackKeys(bad)
