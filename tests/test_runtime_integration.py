"""`navstack up` through the supervisor: real processes, real Zenoh, SIGKILL and restart, clean stop."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import time

import pytest
import zenoh

from shared.schemas import Header, Health, Pose2D, StackKeys, decode, encode
from shared.schemas.keys import SERVICES
from tests.conftest import REPO, peer

pytestmark = pytest.mark.integration


def _alive_events(session: zenoh.Session, keys: StackKeys, keep: list[object]) -> queue.SimpleQueue[tuple[str, str]]:
    events: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
    prefix = keys.alive("")

    def on_sample(sample: zenoh.Sample) -> None:
        events.put((str(sample.key_expr)[len(prefix) :], "up" if sample.kind == zenoh.SampleKind.PUT else "down"))

    keep.append(session.liveliness().declare_subscriber(keys.alive_all, on_sample, history=True))
    return events


def _wait(events: queue.SimpleQueue[tuple[str, str]], wanted: set[tuple[str, str]], timeout: float) -> set:
    deadline = time.monotonic() + timeout
    while wanted and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            wanted.discard(events.get(timeout=0.2))
    return wanted


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().split()[2] != "Z"


def test_up_restarts_a_killed_service_and_stops_cleanly(endpoint: str, tmp_path) -> None:
    keys = StackKeys("itest")
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "navstack.cli",
            "up",
            "--profile",
            "sim",
            "--namespace",
            keys.namespace,
            "--zenoh-listen",
            endpoint,
            "--log-dir",
            str(tmp_path),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        time.sleep(1.0)  # the router binds first
        session = peer(endpoint)
        keep: list[object] = []
        events = _alive_events(session, keys, keep)
        health: dict[str, Health] = {}
        session.declare_subscriber(
            keys.health_all,
            lambda s: health.__setitem__(str(s.key_expr).rsplit("/", 1)[1], decode(s.payload.to_bytes(), Health)),
        )
        poses: queue.SimpleQueue[Pose2D] = queue.SimpleQueue()
        session.declare_subscriber(keys.pose, lambda s: poses.put(decode(s.payload.to_bytes(), Pose2D)))
        assert _wait(events, {(name, "up") for name in SERVICES}, 60.0) == set()

        # Garbage on odom_bridge's input is counted while it keeps serving valid messages.
        session.put(keys.odom_raw, b"\x00\xffnot msgpack at all")
        session.put(keys.odom_raw, encode(Pose2D(header=Header(stamp=1.0), x=1.0, y=2.0, psi=7.0)))
        # The live sim publishes its own odometry too: find the bridged copy of the injected pose.
        seen_until = time.monotonic() + 10.0
        pose = poses.get(timeout=10.0)
        while (pose.x, pose.y) != (1.0, 2.0) and time.monotonic() < seen_until:
            pose = poses.get(timeout=10.0)
        assert (pose.x, pose.y) == (1.0, 2.0) and -3.1416 < pose.psi <= 3.1416
        deadline = time.monotonic() + 5.0
        while (
            time.monotonic() < deadline
            and health.get("odom_bridge") is None
            or (health["odom_bridge"].bad_messages < 1 and time.monotonic() < deadline)
        ):
            time.sleep(0.1)
        assert health["odom_bridge"].bad_messages >= 1
        assert "not msgpack" in health["odom_bridge"].last_error

        # SIGKILL mpc: its token goes, the supervisor restarts it, the token returns.
        deadline = time.monotonic() + 5.0
        while "mpc" not in health and time.monotonic() < deadline:
            time.sleep(0.1)
        old_pid = health["mpc"].pid
        os.kill(old_pid, signal.SIGKILL)
        assert _wait(events, {("mpc", "down"), ("mpc", "up")}, 30.0) == set()
        deadline = time.monotonic() + 5.0
        while health["mpc"].pid == old_pid and time.monotonic() < deadline:
            time.sleep(0.1)
        assert health["mpc"].pid != old_pid
        pids = [h.pid for h in health.values()]
        session.close()
    finally:
        up.send_signal(signal.SIGINT)
        output = up.communicate(timeout=20)[0].decode()
    assert up.returncode == 0, output
    assert "restart" in output
    time.sleep(0.2)
    assert [pid for pid in pids if _pid_alive(pid)] == []


def test_cli_rejects_bad_input_in_one_line() -> None:
    for argv, needle in (
        (["run", "--world", "no-such-world.toml"], "no-such-world"),
        (["up", "--profile", "nope"], "no launch profile"),
        (["run", "--world", "E1", "--seed", "x"], "integer"),
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "navstack.cli", *argv], cwd=REPO, capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], proc.stderr
        assert "Traceback" not in proc.stderr


def test_help_lists_the_seven_subcommands() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "navstack.cli", "--help"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    for command in ("up", "run", "tune", "worker", "eval", "bench", "world"):
        assert command in proc.stdout
