"""ros2_adapter as a real process: CDR in and out on the bridge's keys, through a real Zenoh router.

The test plays zenoh-bridge-ros2dds: it publishes the Go2's CDR payloads (built with the
colleague-tested encoders, i.e. rosbags' serialisation) and reads what the adapter makes of them.
Expected clouds are computed with scipy's rotations, independently of ``frames.py``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from shared.runtime.watchdog import STOP_WITHIN_S
from shared.runtime.zenoh_config import open_session
from shared.schemas import Goal, Header, Health, PointCloud, StackKeys, VelocityCommand, decode, encode
from shared.schemas.cdr import (
    SPORT_API_MOVE,
    SPORT_API_STOP_MOVE,
    decode_sport_request,
    decode_twist,
    encode_odometry,
    encode_pointcloud2,
    encode_pose_stamped,
)
from shared.schemas.keys import ros_key
from shared.sensor_mount import GO2_BASE_HEIGHT_M, GO2_L1_EXTRINSIC
from tests.conftest import REPO, peer

pytestmark = pytest.mark.integration

ROS_NS = "bot1"
KEYS = StackKeys("go2test")


@dataclass
class Collector:
    """Every sample on one key, with its arrival time; filled from the Zenoh callback."""

    samples: list[tuple[float, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    subscriber: zenoh.Subscriber | None = None  # kept alive with the collector

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((time.monotonic(), sample.payload.to_bytes()))

    def payloads(self, since: float = -math.inf) -> list[bytes]:
        with self.lock:
            return [payload for at, payload in self.samples if at >= since]

    def wait(self, predicate: Callable[[list[bytes]], bool], timeout_s: float, since: float = -math.inf) -> list[bytes]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            payloads = self.payloads(since)
            if predicate(payloads):
                return payloads
            time.sleep(0.02)
        return self.payloads(since)


def listen(session: zenoh.Session, key: str) -> Collector:
    collector = Collector()
    collector.subscriber = session.declare_subscriber(key, collector)
    return collector


def latest_health(collector: Collector) -> Health | None:
    payloads = collector.payloads()
    return decode(payloads[-1], Health) if payloads else None


def wait_healthy(
    session: zenoh.Session, keys: StackKeys, services: list[str], timeout_s: float
) -> dict[str, Collector]:
    """Health collectors per service, once each has reported (its build finished, inputs declared)."""
    collectors = {name: listen(session, keys.health(name)) for name in services}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not all(c.payloads() for c in collectors.values()):
        time.sleep(0.1)
    missing = [name for name, c in collectors.items() if not c.payloads()]
    assert not missing, f"no health from {missing} within {timeout_s} s"
    return collectors


def stop_process(process: subprocess.Popen[bytes]) -> None:
    process.terminate()
    try:
        process.wait(5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@dataclass
class AdapterRig:
    session: zenoh.Session
    health: Collector
    process: subprocess.Popen[bytes]


@pytest.fixture(scope="module")
def rig() -> Iterator[AdapterRig]:
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session("router", listen=[endpoint])
    argv = [sys.executable, "-m", "services.ros2_adapter", "--namespace", KEYS.namespace, "--connect", endpoint]
    argv += ["--realtime", "--ros-namespace", f"/{ROS_NS}", "--sport-api"]
    process = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = peer(endpoint)
    try:
        health = wait_healthy(session, KEYS, ["ros2_adapter"], 30.0)["ros2_adapter"]
        yield AdapterRig(session, health, process)
    finally:
        stop_process(process)
        session.close()
        router.close()


def expected_odom_points(sensor: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Reference transform with scipy: ground-projected Go2 L1 extrinsic, then the planar pose."""
    e = GO2_L1_EXTRINSIC
    lidar = Rotation.from_euler("xyz", [e.roll, e.pitch, e.yaw])  # extrinsic x-y-z = Rz Ry Rx
    body = lidar.apply(sensor) + [e.x, e.y, e.z + GO2_BASE_HEIGHT_M]
    return Rotation.from_euler("z", pose[2]).apply(body) + [pose[0], pose[1], 0.0]


def test_cloud_moves_into_the_odom_frame_at_its_stamp(rig: AdapterRig) -> None:
    clouds = listen(rig.session, KEYS.cloud)
    odom_key, cloud_key = f"{ROS_NS}/utlidar/robot_odom", f"{ROS_NS}/utlidar/cloud"
    time.sleep(0.3)
    rig.session.put(odom_key, encode_odometry(1.0, 2.0, 0.2, 0.0, 0.0, 0.0, stamp_s=100.0))
    rig.session.put(odom_key, encode_odometry(1.2, 2.0, 0.4, 0.0, 0.0, 0.0, stamp_s=100.1))
    rng = np.random.default_rng(3)
    sensor = rng.uniform(-4.0, 4.0, size=(200, 3)).astype(np.float32)
    with_nan = np.vstack([sensor, [[np.nan, 0.0, 0.0]]]).astype(np.float32)
    # Between two odometry samples: interpolated pose. Ahead of odometry: it waits for the next sample.
    rig.session.put(cloud_key, encode_pointcloud2(with_nan, 100.05, "utlidar_lidar", extra_fields=True))
    first = clouds.wait(lambda p: len(p) >= 1, 5.0)
    rig.session.put(cloud_key, encode_pointcloud2(sensor, 100.15, "utlidar_lidar", big_endian=True))
    time.sleep(0.3)
    assert len(clouds.payloads()) == 1, "a cloud ahead of odometry must wait for it"
    rig.session.put(odom_key, encode_odometry(1.4, 2.2, 0.6, 0.0, 0.0, 0.0, stamp_s=100.2))
    both = clouds.wait(lambda p: len(p) >= 2, 5.0)
    assert len(first) >= 1 and len(both) == 2
    for payload, stamp, pose in ((both[0], 100.05, (1.1, 2.0, 0.3)), (both[1], 100.15, (1.3, 2.1, 0.5))):
        cloud = decode(payload, PointCloud)
        assert cloud.header.stamp == pytest.approx(stamp) and cloud.header.tick == -1
        assert cloud.header.frame_id == "odom"
        np.testing.assert_allclose(cloud.points, expected_odom_points(sensor.astype(np.float64), pose), atol=2e-5)


def test_goal_pose_becomes_a_goal_with_a_new_id_each(rig: AdapterRig) -> None:
    goals = listen(rig.session, KEYS.goal)
    time.sleep(0.3)
    rig.session.put(f"{ROS_NS}/goal_pose", encode_pose_stamped(3.0, -1.0, 0.5, stamp_s=0.0, frame_id="odom"))
    rig.session.put(f"{ROS_NS}/goal_pose", encode_pose_stamped(3.0, -1.0, 0.5, stamp_s=7.0, frame_id="odom"))
    received = [decode(p, Goal) for p in goals.wait(lambda p: len(p) >= 2, 5.0)]
    assert len(received) == 2
    assert [(g.x, g.y, g.tolerance_m) for g in received] == [(3.0, -1.0, 0.5)] * 2
    assert received[1].goal_id > received[0].goal_id
    assert received[1].header.stamp == 7.0 and received[0].header.stamp > 1e9  # a zero stamp becomes wall time


def _command(vx: float, vy: float, omega: float, stamp: float | None = None) -> bytes:
    header = Header(stamp=time.time() if stamp is None else stamp, frame_id="base_link")
    return encode(VelocityCommand(header=header, vx=vx, vy=vy, omega=omega))


def test_a_stale_future_or_replayed_cmd_vel_goes_out_as_zero_and_stop_move(rig: AdapterRig) -> None:
    twists = listen(rig.session, f"{ROS_NS}/cmd_vel")
    sport = listen(rig.session, f"{ROS_NS}/api/sport/request")
    time.sleep(0.3)
    now = time.time()
    sent = [(0.4, now - 5.0), (0.4, now + 5.0), (0.3, now), (0.4, now - 0.1), (0.3, time.time())]
    for vx, stamp in sent:
        rig.session.put(KEYS.cmd_vel, _command(vx, 0.0, 0.0, stamp))
    received = [decode_twist(p) for p in twists.wait(lambda p: len(p) >= 5, 5.0)]
    assert [t.vx for t in received[:5]] == pytest.approx([0.0, 0.0, 0.3, 0.0, 0.3])  # old, future, replayed: 0
    requests = [decode_sport_request(p) for p in sport.wait(lambda p: len(p) >= 5, 5.0)]
    assert [r.api_id for r in requests[:5]] == [SPORT_API_STOP_MOVE] * 2 + [SPORT_API_MOVE, SPORT_API_STOP_MOVE] + [
        SPORT_API_MOVE
    ]
    assert len(twists.wait(lambda p: len(p) >= 6, 5.0)) == 6  # the watchdog's zero, before the next test listens


def test_cmd_vel_goes_out_as_a_clipped_twist_and_sport_requests(rig: AdapterRig) -> None:
    twists = listen(rig.session, f"{ROS_NS}/cmd_vel")
    sport = listen(rig.session, f"{ROS_NS}/api/sport/request")
    time.sleep(0.3)
    sent = [(0.4, -0.2, 0.3), (2.0, -1.0, -3.0), (-2.0, 0.7, 2.0), (0.0, 0.0, 0.0)]
    for command in sent:
        rig.session.put(KEYS.cmd_vel, _command(*command))
    received = [decode_twist(p) for p in twists.wait(lambda p: len(p) >= 4, 5.0)]
    # Built-in limits (no --params): vx in [-0.5, 1.0], |vy| <= 0.5, |omega| <= 1.5.
    expected = [(0.4, -0.2, 0.3), (1.0, -0.5, -1.5), (-0.5, 0.5, 1.5), (0.0, 0.0, 0.0)]
    assert [(t.vx, t.vy, t.omega) for t in received] == pytest.approx(expected)
    requests = [decode_sport_request(p) for p in sport.wait(lambda p: len(p) >= 4, 5.0)]
    assert [r.api_id for r in requests] == [SPORT_API_MOVE] * 3 + [SPORT_API_STOP_MOVE]
    moves = [json.loads(r.parameter) for r in requests[:3]]
    assert [(m["x"], m["y"], m["z"]) for m in moves] == pytest.approx(expected[:3])
    assert len({r.request_id for r in requests}) == 4


def test_malformed_cdr_is_counted_and_not_fatal(rig: AdapterRig) -> None:
    before = latest_health(rig.health)
    assert before is not None
    for name in ("utlidar/cloud", "utlidar/robot_odom", "goal_pose"):
        rig.session.put(f"{ROS_NS}/{name}", b"\x00\x01\x00\x00garbage")
    rig.session.put(KEYS.cmd_vel, b"not msgpack")

    def counted(payloads: list[bytes]) -> bool:
        return bool(payloads) and decode(payloads[-1], Health).bad_messages >= before.bad_messages + 4

    after = decode(rig.health.wait(counted, 5.0)[-1], Health)
    assert after.bad_messages == before.bad_messages + 4
    assert rig.process.poll() is None
    goals = listen(rig.session, KEYS.goal)
    time.sleep(0.3)
    rig.session.put(f"{ROS_NS}/goal_pose", encode_pose_stamped(1.0, 1.0, 0.0, stamp_s=1.0))
    assert goals.wait(lambda p: len(p) >= 1, 5.0), "the adapter stopped serving after bad payloads"


def test_ros_keys_map_as_the_bridge_maps_ros_names() -> None:
    assert ros_key("/bot1", "/cmd_vel") == "bot1/cmd_vel"
    assert ros_key("", "/utlidar/cloud") == "utlidar/cloud"
    assert ros_key("/", "goal_pose") == "goal_pose"
    assert ros_key("/fleet/go2/", "api/sport/request") == "fleet/go2/api/sport/request"
    with pytest.raises(ValueError, match="bad ROS key"):
        ros_key("/bot*", "cmd_vel")


def test_silence_after_a_command_gives_one_zero_twist_and_stop_move_within_the_watchdog(rig: AdapterRig) -> None:
    twists = listen(rig.session, f"{ROS_NS}/cmd_vel")
    sport = listen(rig.session, f"{ROS_NS}/api/sport/request")
    time.sleep(0.3)
    sent_at = time.monotonic()
    rig.session.put(KEYS.cmd_vel, _command(0.5, 0.1, 0.2))
    twists.wait(lambda p: len(p) >= 2, 3.0)
    time.sleep(1.0)  # long enough for a flood, if there were one
    with twists.lock:
        arrivals = [(at - sent_at, decode_twist(p)) for at, p in twists.samples]
    assert [(t.vx, t.vy, t.omega) for _, t in arrivals] == pytest.approx([(0.5, 0.1, 0.2), (0.0, 0.0, 0.0)])
    assert arrivals[1][0] < STOP_WITHIN_S + 0.1  # the promise, and 0.1 s for a loaded machine
    requests = [decode_sport_request(p) for p in sport.payloads()]
    assert [r.api_id for r in requests] == [SPORT_API_MOVE, SPORT_API_STOP_MOVE]
    assert decode(rig.health.wait(lambda p: bool(p), 2.0)[-1], Health).counts.get("watchdog_stops", 0) >= 1
