"""The live tools against a real `navstack up --profile sim` (live world, real processes, real Zenoh):
goal --wait, cancel, status through a killed and restarted service, echo; and with nothing running."""

from __future__ import annotations

import base64
import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest
from websockets.sync.client import connect
from websockets.typing import Subprotocol

from navstack.topics import message_dict, message_line
from shared.schemas import Header, PointCloud
from shared.schemas.keys import SERVICES
from tests.conftest import REPO, decode_protobuf, free_port

# Generous bounds: on a shared, heavily loaded machine service start-up alone can take minutes.
pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]
PATIENT = ("--stall-timeout", "30", "--progress-timeout", "120")  # a loaded machine slows real time


def navstack(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "navstack.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


def status_json(endpoint: str) -> dict[str, Any] | None:
    proc = navstack("status", "--json", "--window", "1.2", "--zenoh-connect", endpoint)
    return json.loads(proc.stdout) if proc.returncode == 0 else None


def wait_for(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


FOXGLOVE_PORT = free_port()


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path_factory.mktemp("live")
    up = subprocess.Popen(
        [sys.executable, "-m", "navstack.cli", "up", "--profile", "sim", "--world", "E1"]
        + ["--zenoh-listen", endpoint, "--log-dir", str(logs), "--foxglove", str(FOXGLOVE_PORT)],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=open(logs / "up.err", "wb"),  # noqa: SIM115 - closed with the process
    )
    try:

        def all_alive() -> bool:
            report = status_json(endpoint)
            return report is not None and all(report["services"].get(s, {}).get("alive") for s in SERVICES)

        wait_for(all_alive, 400.0, "the live stack")
        yield endpoint
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(30)


def test_echo_prints_count_json_lines(live: str) -> None:
    proc = navstack("echo", "odom/pose", "--count", "3", "--json", "--zenoh-connect", live)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 3
    for line in lines:
        pose = json.loads(line)
        assert pose["key"] == "nav/odom/pose" and {"x", "y", "psi", "header"} <= set(pose)


def test_goal_wait_drives_the_live_sim_to_the_goal(live: str) -> None:
    pose = json.loads(navstack("echo", "odom/pose", "--count", "1", "--json", "--zenoh-connect", live).stdout)
    goal = (pose["x"] + 2.0, pose["y"])
    proc = navstack("goal", f"{goal[0]},{goal[1]}", "--wait", *PATIENT, "--zenoh-connect", live, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "reached" in proc.stderr and "distance left" in proc.stderr
    after = json.loads(navstack("echo", "odom/pose", "--count", "1", "--json", "--zenoh-connect", live).stdout)
    assert abs(after["x"] - goal[0]) < 0.7 and abs(after["y"] - goal[1]) < 0.7


def test_cancel_stops_the_robot_and_fails_the_waiting_goal(live: str) -> None:
    # 10 m ahead along the south lane, and cancelled on the waiting command's own progress line:
    # with 6 m and a fresh `navstack echo` process per poll, a slow host let the robot arrive first
    waiting = subprocess.Popen(
        [sys.executable, "-m", "navstack.cli", "goal", "4,-8", "--wait", *PATIENT, "--zenoh-connect", live],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert waiting.stderr is not None
        deadline = time.monotonic() + 180.0
        for line in waiting.stderr:  # "distance left D m  speed S m/s  T s" once a second
            speed = re.search(r"speed\s+([0-9.]+) m/s", line)
            if speed is not None and float(speed.group(1)) > 0.2:
                break
            assert time.monotonic() < deadline, "the robot did not drive"
        else:
            pytest.fail(f"navstack goal --wait ended before the robot drove (exit {waiting.wait()})")
        cancel = navstack("cancel", "--zenoh-connect", live)
        assert cancel.returncode == 0, cancel.stdout + cancel.stderr
        assert "stopped" in cancel.stdout
        assert waiting.wait(120) == 1
        assert "goal cancelled" in waiting.stderr.read()
    finally:
        waiting.kill()
        waiting.wait()


def test_foxglove_client_decodes_cloud_grid_transform_and_sends_a_goal(live: str) -> None:
    """A Foxglove WebSocket client (foxglove.sdk.v1): subscribe, decode, and drive the robot by
    publishing a PoseStamped on /goal_pose, as the 3D panel's goal tool does."""
    wanted = {"/nav/cloud": "foxglove.PointCloud", "/nav/grid": "foxglove.Grid", "/nav/tf": "foxglove.FrameTransform"}
    with connect(f"ws://127.0.0.1:{FOXGLOVE_PORT}", subprotocols=[Subprotocol("foxglove.sdk.v1")]) as ws:
        channels: dict[str, dict[str, Any]] = {}
        while not set(wanted) <= set(channels):
            message = json.loads(ws.recv(timeout=60))
            if message["op"] == "advertise":
                channels.update({c["topic"]: c for c in message["channels"]})
        by_subscription = {}
        for sub_id, topic in enumerate(wanted, 1):
            assert channels[topic]["schemaName"] == wanted[topic] and channels[topic]["encoding"] == "protobuf"
            by_subscription[sub_id] = (topic, base64.b64decode(channels[topic]["schema"]))
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": i, "channelId": channels[t]["id"]} for i, (t, _) in by_subscription.items()
                    ],
                }
            )
        )
        ws.send(
            json.dumps(
                {
                    "op": "advertise",
                    "channels": [
                        {
                            "id": 1,
                            "topic": "/goal_pose",
                            "encoding": "json",
                            "schemaName": "geometry_msgs/msg/PoseStamped",
                        }
                    ],
                }
            )
        )
        received: dict[str, Any] = {}
        goal: tuple[float, float] | None = None
        deadline = time.monotonic() + 240.0
        while time.monotonic() < deadline:
            frame = ws.recv(timeout=60)
            if not isinstance(frame, bytes) or frame[0] != 1:
                continue
            sub_id, _receive_ns = struct.unpack_from("<IQ", frame, 1)
            topic, schema = by_subscription[sub_id]
            received[topic] = decode_protobuf(wanted[topic], schema, frame[13:])
            if topic != "/nav/tf":
                continue
            x, y = received[topic].translation.x, received[topic].translation.y
            if goal is None:
                goal = (x + 1.5, y)
                pose = {
                    "header": {"frame_id": "odom"},
                    "pose": {"position": {"x": goal[0], "y": goal[1], "z": 0.0}, "orientation": {"w": 1.0}},
                }
                ws.send(b"\x01" + struct.pack("<I", 1) + json.dumps(pose).encode())
            elif math.hypot(goal[0] - x, goal[1] - y) < 0.6 and set(received) == set(wanted):
                break
        assert goal is not None and math.hypot(goal[0] - x, goal[1] - y) < 0.6, (goal, x, y)
    cloud, grid, tf = received["/nav/cloud"], received["/nav/grid"], received["/nav/tf"]
    assert cloud.point_stride == 12 and len(cloud.data) >= 12 and len(cloud.data) % 12 == 0
    assert grid.column_count > 0 and grid.cell_size.x > 0 and grid.fields[0].name == "probability"
    assert (tf.parent_frame_id, tf.child_frame_id) == ("odom", "base_link")


def test_status_shows_a_killed_service_down_then_restarted(live: str) -> None:
    before = status_json(live)
    assert before is not None and before["profile"] == "sim"
    mapper = before["services"]["mapper"]
    assert mapper["alive"] and mapper["restarts"] == 0 and mapper["loop_hz"].get("grid", 0) > 0
    assert before["age_s"]["pose"] is not None
    watch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "navstack.cli",
            "status",
            "--watch",
            "--json",
            "--window",
            "0.3",
            "--zenoh-connect",
            live,
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
        # Started as a script's background job is: SIGINT ignored. Ctrl-C must still end it.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        assert watch.stdout is not None
        assert json.loads(watch.stdout.readline())["services"]["mapper"]["alive"]
        os.kill(mapper["pid"], signal.SIGKILL)
        seen_down = False
        deadline = time.monotonic() + 300.0
        while time.monotonic() < deadline:
            now = json.loads(watch.stdout.readline())["services"]["mapper"]
            seen_down = seen_down or not now["alive"]
            if seen_down and now["alive"]:
                break
        assert seen_down and now["alive"], now
        assert now["restarts"] == 1 and now["pid"] != mapper["pid"]
    finally:
        watch.send_signal(signal.SIGINT)
        watch.communicate(timeout=60)  # reads what it still prints: a full pipe would block its exit
    text = navstack("status", "--window", "1.2", "--zenoh-connect", live)
    assert text.returncode == 0 and "mapper" in text.stdout and "restarts" in text.stdout


def test_tools_with_nothing_running_say_so_in_one_line() -> None:
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    for args in (["status"], ["goal", "1,2"], ["echo", "odom/pose", "--count", "1"], ["cancel"]):
        proc = navstack(*args, "--zenoh-connect", nowhere, timeout=120)
        assert proc.returncode == 1, (args, proc.stdout, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and "no Zenoh router" in proc.stderr


def test_echo_summarises_large_arrays_unless_full() -> None:
    cloud = PointCloud.from_points(Header(stamp=1.5), [[float(i), 0.0, 0.5] for i in range(100)])
    short = message_dict(cloud)
    assert short["data"] == "<1200 bytes>" and short["count"] == 100
    full = message_dict(cloud, full=True)
    assert PointCloud.model_validate_json(json.dumps(full)) == cloud
    assert 'data="<1200 bytes>"' in message_line("nav/sensors/cloud", cloud)
