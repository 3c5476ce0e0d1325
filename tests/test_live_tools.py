"""The live tools against a real `navstack up --profile sim` (live world, real processes, real Zenoh):
goal --wait, cancel, status through a killed and restarted service, echo; and with nothing running."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest

from navstack.topics import message_dict, message_line
from shared.schemas import Header, PointCloud
from shared.schemas.keys import SERVICES
from tests.conftest import REPO, free_port

pytestmark = pytest.mark.integration
START = (-8.0, -8.0)  # E1's first spawn: open ground to the east


def navstack(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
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


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path_factory.mktemp("live")
    up = subprocess.Popen(
        [sys.executable, "-m", "navstack.cli", "up", "--profile", "sim", "--world", "E1"]
        + ["--zenoh-listen", endpoint, "--log-dir", str(logs)],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=open(logs / "up.err", "wb"),  # noqa: SIM115 - closed with the process
    )
    try:

        def all_alive() -> bool:
            report = status_json(endpoint)
            return report is not None and all(report["services"].get(s, {}).get("alive") for s in SERVICES)

        wait_for(all_alive, 90.0, "the live stack")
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
    proc = navstack("goal", f"{goal[0]},{goal[1]}", "--wait", "--zenoh-connect", live, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "reached" in proc.stderr and "distance left" in proc.stderr
    after = json.loads(navstack("echo", "odom/pose", "--count", "1", "--json", "--zenoh-connect", live).stdout)
    assert abs(after["x"] - goal[0]) < 0.7 and abs(after["y"] - goal[1]) < 0.7


def test_cancel_stops_the_robot_and_fails_the_waiting_goal(live: str) -> None:
    waiting = subprocess.Popen(
        [sys.executable, "-m", "navstack.cli", "goal", "0,-8", "--wait", "--zenoh-connect", live],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for(
            lambda: (
                json.loads(navstack("echo", "odom/pose", "--count", "1", "--json", "--zenoh-connect", live).stdout)[
                    "vx"
                ]
                > 0.2
            ),
            60.0,
            "the robot to drive",
        )
        cancel = navstack("cancel", "--zenoh-connect", live)
        assert cancel.returncode == 0, cancel.stdout + cancel.stderr
        assert "stopped" in cancel.stdout
        _, err = waiting.communicate(timeout=30)
        assert waiting.returncode == 1 and "goal cancelled" in err
    finally:
        waiting.kill()
        waiting.wait()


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
    )
    try:
        assert watch.stdout is not None
        assert json.loads(watch.stdout.readline())["services"]["mapper"]["alive"]
        os.kill(mapper["pid"], signal.SIGKILL)
        seen_down = False
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline:
            now = json.loads(watch.stdout.readline())["services"]["mapper"]
            seen_down = seen_down or not now["alive"]
            if seen_down and now["alive"]:
                break
        assert seen_down and now["alive"], now
        assert now["restarts"] == 1 and now["pid"] != mapper["pid"]
    finally:
        watch.send_signal(signal.SIGINT)
        watch.wait(10)
    text = navstack("status", "--window", "1.2", "--zenoh-connect", live)
    assert text.returncode == 0 and "mapper" in text.stdout and "restarts" in text.stdout


def test_tools_with_nothing_running_say_so_in_one_line() -> None:
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    for args in (["status"], ["goal", "1,2"], ["echo", "odom/pose", "--count", "1"], ["cancel"]):
        proc = navstack(*args, "--zenoh-connect", nowhere, timeout=30)
        assert proc.returncode == 1, (args, proc.stdout, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and "no Zenoh router" in proc.stderr


def test_echo_summarises_large_arrays_unless_full() -> None:
    cloud = PointCloud.from_points(Header(stamp=1.5), [[float(i), 0.0, 0.5] for i in range(100)])
    short = message_dict(cloud)
    assert short["data"] == "<1200 bytes>" and short["count"] == 100
    full = message_dict(cloud, full=True)
    assert PointCloud.model_validate_json(json.dumps(full)) == cloud
    assert 'data="<1200 bytes>"' in message_line("nav/sensors/cloud", cloud)
