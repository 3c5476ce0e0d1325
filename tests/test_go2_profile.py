"""`navstack up --profile go2` with the sim in bridge mode: an E2 task through the bridge's bytes only.

The sim (``--bridge``) plays the Go2 behind zenoh-bridge-ros2dds: nav_msgs/Odometry on
``utlidar/robot_odom``, PointCloud2 on ``utlidar/cloud`` in the sensor frame, the task's goal as
a PoseStamped on ``goal_pose`` (as RViz sends it), and it drives on the Twist from ``cmd_vel``.
Nothing else passes between the sim and the stack (no EpisodeStart, Ready or clock).
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from navstack.mission import request_episode
from shared.params import load_params
from shared.runtime.watchdog import STOP_WITHIN_S
from shared.schemas import EpisodeRequest, EpisodeResult, Health, StackKeys, decode
from shared.schemas.cdr import TwistFrame, decode_twist
from tests.conftest import REPO, free_port, peer
from tests.test_go2_adapter import Collector, listen, stop_process, wait_healthy

pytestmark = pytest.mark.integration

KEYS = StackKeys("go2p")
STACK = ["ros2_adapter", "odom_bridge", "mapper", "planner", "mpc", "tracker", "monitor"]
GO2_PARAMS = load_params(REPO / "params" / "go2.toml")
LIMITS = GO2_PARAMS.limits


@dataclass
class Go2Stack:
    endpoint: str
    session: zenoh.Session
    health: dict[str, Collector]
    up: subprocess.Popen[bytes]


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Go2Stack]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path_factory.mktemp("go2_logs")
    argv = [sys.executable, "-m", "navstack.cli", "up", "--profile", "go2", "--zenoh-listen", endpoint]
    argv += ["--namespace", KEYS.namespace, "--log-dir", str(logs)]
    up = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session: zenoh.Session | None = None
    try:
        time.sleep(1.0)  # the router binds first
        session = peer(endpoint)
        yield Go2Stack(endpoint, session, wait_healthy(session, KEYS, STACK, 60.0), up)
    finally:
        stop_process(up)
        if session is not None:
            session.close()
        assert up.returncode == 0, f"navstack up exited with {up.returncode}; logs in {logs}"


def run_episode(stack: Go2Stack, request: EpisodeRequest) -> EpisodeResult:
    return request_episode(stack.session, KEYS, request, timeout_s=120.0)


def is_zero(twist: TwistFrame) -> bool:
    return (twist.vx, twist.vy, twist.omega) == (0.0, 0.0, 0.0)


def within_limits(vx: float, vy: float, omega: float) -> bool:
    eps = 1e-9
    return (
        LIMITS.vx_min - eps <= vx <= LIMITS.vx_max + eps
        and abs(vy) <= LIMITS.vy_max + eps
        and abs(omega) <= LIMITS.omega_max + eps
    )


def test_e2_task_through_bridge_bytes_then_zero_and_silence_after_inputs_stop(stack: Go2Stack) -> None:
    twists = listen(stack.session, "cmd_vel")
    odometry = listen(stack.session, "utlidar/robot_odom")
    sim_argv = [sys.executable, "-m", "services.sim", "--namespace", KEYS.namespace, "--connect", stack.endpoint]
    sim = subprocess.Popen(
        [*sim_argv, "--realtime", "--bridge", "--world", "E2"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_healthy(stack.session, KEYS, ["sim"], 30.0)
        result = run_episode(stack, EpisodeRequest(world="E2", task="e2_smoke", record_trace=False))
        assert result.stack_failure == ""
        assert result.success and not result.collision and not result.timed_out
        assert result.goals_reached == result.goal_count == 1
        assert result.d_remaining <= 0.5

        # Inputs stop with the episode. Until the last pose is stale_after_s old the stack may still
        # command (a zero, say for a plan drifting past max_offset_m, and then a fresh plan's
        # command); from then on, with a loop period and transport to spare, zeros or silence only,
        # and the last Twist is a zero.
        last_odometry = odometry.samples[-1][0]
        stale_from = last_odometry + GO2_PARAMS.tracker.stale_after_s + STOP_WITHIN_S
        twists.wait(lambda payloads: any(is_zero(decode_twist(p)) for p in payloads), 10.0, last_odometry)
        time.sleep(max(0.0, stale_from - time.monotonic()) + 1.5)
        with twists.lock:
            timeline = [(at, decode_twist(p)) for at, p in twists.samples if at >= last_odometry]
        shown = [(round(at - last_odometry, 3), (t.vx, t.vy, t.omega)) for at, t in timeline]
        assert timeline and is_zero(timeline[-1][1]), f"the last Twist is not a zero: {shown}"
        assert all(is_zero(t) for at, t in timeline if at >= stale_from), f"a command on stale inputs: {shown}"

        # Inputs return (a second, short episode): commands resume and the robot gets there again.
        resumed_from = time.monotonic()
        again = run_episode(
            stack, EpisodeRequest(world="E2", task="", start=(-7.2, 0.0, 0.0), goals=[(-6.0, 0.3)], record_trace=False)
        )
        assert again.success and not again.collision
        resumed = [decode_twist(p) for p in twists.payloads(resumed_from)]
        assert any(not is_zero(t) for t in resumed)
    finally:
        stop_process(sim)

    sent = [decode_twist(p) for p in twists.payloads()]
    assert sent and all(within_limits(t.vx, t.vy, t.omega) for t in sent)
    assert all(within_limits(*command) for command in result.commands + again.commands)


def test_malformed_cdr_is_counted_in_health_and_the_stack_serves_on(stack: Go2Stack) -> None:
    def bad(service: str) -> int:
        return decode(stack.health[service].payloads()[-1], Health).bad_messages

    before = {name: bad(name) for name in ("ros2_adapter", "odom_bridge")}
    for key in ("utlidar/robot_odom", "utlidar/cloud", "goal_pose"):
        stack.session.put(key, b"\x00\x01\x00\x00\xff\xff")
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and (
        bad("ros2_adapter") < before["ros2_adapter"] + 3 or bad("odom_bridge") < before["odom_bridge"] + 1
    ):
        time.sleep(0.1)
    assert bad("ros2_adapter") == before["ros2_adapter"] + 3
    assert bad("odom_bridge") == before["odom_bridge"] + 1
    assert stack.up.poll() is None
    reports = {name: len(stack.health[name].payloads()) for name in STACK}
    time.sleep(1.5)
    assert all(len(stack.health[name].payloads()) > reports[name] for name in STACK), "a service stopped reporting"


def test_profile_uses_the_go2_params_unless_told_otherwise() -> None:
    from deploy.stack import launch_variables
    from deploy.supervisor import Supervisor, load_launch

    launch = load_launch("go2")
    default = Supervisor(launch, launch_variables("nav", "tcp/0.0.0.0:7447", None, False), Path("/nonexistent"))
    given = REPO / "params" / "baseline.toml"
    explicit = Supervisor(launch, launch_variables("nav", "tcp/0.0.0.0:7447", given, False), Path("/nonexistent"))
    for supervisor, params in ((default, REPO / "params" / "go2.toml"), (explicit, given)):
        stack_args = [c.argv for c in supervisor.children if not c.spec.router]
        assert all(f"--params={params}" in argv and "--robot" in argv for argv in stack_args)
        assert {c.spec.name for c in supervisor.children} == {"router", *STACK}
    assert (LIMITS.vx_min, LIMITS.vx_max, LIMITS.vy_max, LIMITS.omega_max) == (-1.0, 1.0, 0.5, 1.5)
