"""The sim's bridge mode (services/sim/bridge_io.py): CDR as a Go2 behind zenoh-bridge-ros2dds sends it.

References are independent: scipy rotations for the sensor frame, the closed-form circular arc
for the odometry carried forward between ticks, the colleague's rosbags-based decoders for the
wire format. One Zenoh session without a router: its own subscribers receive its publications.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from services.ros2_adapter.frames import cloud_to_odom
from services.sim.bridge_io import ODOM_PERIOD_S, BridgeIO, world_to_sensor
from services.sim.physics import RobotState
from shared.runtime.zenoh_config import open_session
from shared.schemas import MessageError
from shared.schemas.cdr import decode_odometry, decode_pointcloud2, encode_twist
from shared.sensor_mount import GO2_BASE_HEIGHT_M, GO2_L1_EXTRINSIC, SensorExtrinsic, ground_extrinsic

MOUNT = SensorExtrinsic(x=0.3, y=-0.05, z=0.1, roll=0.2, pitch=2.9, yaw=-0.4)


def test_world_to_sensor_matches_scipy_and_inverts_the_adapters_transform() -> None:
    rng = np.random.default_rng(7)
    world = rng.uniform(-6.0, 6.0, size=(500, 3))
    pose = (1.5, -2.0, 2.7)
    sensor = world_to_sensor(world, pose, MOUNT)
    lidar = Rotation.from_euler("xyz", [MOUNT.roll, MOUNT.pitch, MOUNT.yaw])
    body = Rotation.from_euler("z", pose[2]).inv().apply(world - [pose[0], pose[1], 0.0])
    np.testing.assert_allclose(sensor, lidar.inv().apply(body - [MOUNT.x, MOUNT.y, MOUNT.z]), atol=1e-5)
    assert sensor.dtype == np.float32
    np.testing.assert_allclose(cloud_to_odom(sensor, MOUNT, pose), world, atol=2e-5)


def test_world_to_sensor_rejects_a_bad_shape() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        world_to_sensor(np.zeros((4, 2)), (0.0, 0.0, 0.0), MOUNT)


@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    local = open_session("peer")
    yield local
    local.close()


class Inbox:
    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.payloads.append(sample.payload.to_bytes())

    def wait_for(self, count: int, timeout_s: float = 3.0) -> list[bytes]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and len(self.payloads) < count:
            time.sleep(0.01)
        with self._lock:
            return list(self.payloads)


def arc(state: RobotState, dt: float) -> tuple[float, float, float]:
    """Closed-form pose after ``dt`` at body velocity (vx, 0) and yaw rate omega != 0."""
    v, w, yaw = state.vx, state.omega, state.yaw
    x = state.x + v / w * (math.sin(yaw + w * dt) - math.sin(yaw))
    y = state.y - v / w * (math.cos(yaw + w * dt) - math.cos(yaw))
    return x, y, math.remainder(yaw + w * dt, 2 * math.pi)


def test_odometry_is_50_hz_and_exact_at_every_tick(session: zenoh.Session) -> None:
    bridge = BridgeIO(session, ros_namespace="/simtest")
    inbox = Inbox(session, "simtest/utlidar/robot_odom")
    time.sleep(0.1)
    bridge.start(time.monotonic())
    states = [
        RobotState(t=0.05 * k, x=0.3 * k, y=-0.1 * k, yaw=3.0 + 0.1 * k, vx=0.8, vy=0.0, omega=1.2) for k in range(4)
    ]
    for state in states:  # four 20 Hz ticks: sim time 0 .. 0.2
        bridge.publish_odometry(state, state.t)
        bridge.wait(state, state.t, state.t + 0.05)
    frames = [decode_odometry(p) for p in inbox.wait_for(10)]
    assert len(frames) == 10  # samples at 0, 0.02, ..., 0.18 s
    stamps = np.array([f.stamp_s for f in frames])
    np.testing.assert_allclose(np.diff(stamps), ODOM_PERIOD_S, atol=1e-5)
    assert stamps[0] == pytest.approx(bridge.stamp(0.0), abs=1e-6)
    for j, frame in enumerate(frames):
        sample_t = j * ODOM_PERIOD_S
        state = states[int(sample_t / 0.05 + 1e-9)]  # the newest tick at or before the sample
        x, y, yaw = arc(state, sample_t - state.t)
        assert (frame.x, frame.y) == pytest.approx((x, y), abs=1e-9)
        assert math.remainder(frame.yaw - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert (frame.vx, frame.vy, frame.omega) == pytest.approx((state.vx, state.vy, state.omega))
        assert (frame.frame_id, frame.child_frame_id) == ("odom", "base_link")
    # Clouds come at 10 Hz (every second tick): their stamps are samples that are the tick's own pose.
    assert frames[5].x == pytest.approx(states[2].x) and frames[5].stamp_s == pytest.approx(bridge.stamp(0.1))


def test_cloud_in_the_sensor_frame_and_twist_commands(session: zenoh.Session) -> None:
    bridge = BridgeIO(session)
    inbox = Inbox(session, "utlidar/cloud")
    time.sleep(0.1)
    bridge.start(time.monotonic())
    truth = RobotState(t=0.1, x=2.0, y=1.0, yaw=-0.5, vx=0.0, vy=0.0, omega=0.0)
    world = np.array([[3.0, 1.0, 0.5], [2.0, 3.0, 0.0], [-1.0, 0.0, 1.2]], dtype=np.float32)
    bridge.publish_cloud(world, truth, 0.1)
    cloud = decode_pointcloud2(inbox.wait_for(1)[0])
    assert cloud.frame_id == "utlidar_lidar" and cloud.stamp_s == pytest.approx(bridge.stamp(0.1), abs=1e-6)
    mount = ground_extrinsic(GO2_L1_EXTRINSIC, GO2_BASE_HEIGHT_M)
    np.testing.assert_allclose(cloud_to_odom(cloud.points, mount, (2.0, 1.0, -0.5)), world, atol=2e-5)

    command = bridge.command(encode_twist(0.5, -0.2, 0.7))
    assert (command.vx, command.vy, command.omega) == (0.5, -0.2, 0.7)
    with pytest.raises(MessageError, match="cmd_vel"):
        bridge.command(b"\x00\x01\x00\x00\x01")
