"""The fail-safe command path through real processes: kills, freezes and blind scans.

A real-time mission runs under the supervisor and its health watch (what ``navstack run`` and
``navstack up`` use); the test signals services from outside, as an attacker or a crash would, and
reads what the sim applied tick by tick (``EpisodeResult.commands``) against the sim clock.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy.stack import SUPERVISOR, AliveWatcher, HealthWatch, launch_variables, make_supervisor
from deploy.supervisor import HUNG_AFTER_S, Supervisor
from navstack.mission import params_toml, request_episode
from services.monitor.service import CHAIN
from shared.params import StackParams
from shared.runtime.clock import TICK_S
from shared.runtime.watchdog import STOP_WITHIN_S
from shared.schemas import (
    Clock,
    EpisodeRequest,
    EpisodeResult,
    Header,
    Health,
    PointCloud,
    Pose2D,
    StackKeys,
    VelocityCommand,
    decode,
    encode,
)
from shared.schemas.keys import SERVICES
from tests.conftest import REPO, peer

pytestmark = pytest.mark.integration


@dataclass
class Bus:
    """What the test sees on the bus, with arrival times (monotonic)."""

    health: dict[str, Health] = field(default_factory=dict)
    cmd_vel: list[tuple[float, VelocityCommand]] = field(default_factory=list)
    cmd_raw: list[tuple[float, VelocityCommand]] = field(default_factory=list)
    tick: int = -1
    lock: threading.Lock = field(default_factory=threading.Lock)
    keep: list[object] = field(default_factory=list)

    def listen(self, session: zenoh.Session, keys: StackKeys) -> None:
        def commands(target: list[tuple[float, VelocityCommand]]):
            def callback(sample: zenoh.Sample) -> None:
                with self.lock:
                    target.append((time.monotonic(), decode(sample.payload.to_bytes(), VelocityCommand)))

            return callback

        def on_health(sample: zenoh.Sample) -> None:
            health = decode(sample.payload.to_bytes(), Health)
            self.health[health.service] = health

        def on_clock(sample: zenoh.Sample) -> None:
            self.tick = decode(sample.payload.to_bytes(), Clock).tick

        self.keep += [
            session.declare_subscriber(keys.cmd_vel, commands(self.cmd_vel)),
            session.declare_subscriber(keys.cmd_raw, commands(self.cmd_raw)),
            session.declare_subscriber(keys.health_all, on_health),
            session.declare_subscriber(keys.clock, on_clock),
        ]

    def arrivals(self, which: list[tuple[float, VelocityCommand]], since: float, until: float = np.inf) -> list:
        with self.lock:
            return [c for at, c in which if since <= at < until]


@dataclass
class Stack:
    session: zenoh.Session
    keys: StackKeys
    supervisor: Supervisor
    guard: HealthWatch
    bus: Bus

    def supervise_for(self, seconds: float, until: object = None) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not (callable(until) and until()):
            self.guard.check()
            time.sleep(0.05)

    def moving(self, since: float) -> bool:
        return any(abs(c.vx) + abs(c.vy) > 0.05 for c in self.bus.arrivals(self.bus.cmd_vel, since))


@pytest.fixture
def stack(endpoint: str, tmp_path: Path) -> Iterator[Stack]:
    keys = StackKeys("cptest")
    supervisor = make_supervisor("sim", launch_variables(keys.namespace, endpoint, None, True), tmp_path)
    supervisor.start()
    session = peer(endpoint)
    bus = Bus()
    bus.listen(session, keys)
    try:
        assert AliveWatcher(session, keys).wait_for(SERVICES, 60.0, supervisor) == set()
        yield Stack(session, keys, supervisor, HealthWatch(session, keys, supervisor), bus)
    finally:
        session.close()
        supervisor.stop()


def start_mission(stack: Stack, request: EpisodeRequest) -> queue.SimpleQueue[EpisodeResult | BaseException]:
    out: queue.SimpleQueue[EpisodeResult | BaseException] = queue.SimpleQueue()

    def run() -> None:
        try:
            out.put(request_episode(stack.session, stack.keys, request, 240.0))
        except BaseException as error:  # handed to the test thread
            out.put(error)

    threading.Thread(target=run, daemon=True).start()
    return out


LONG_RUN = EpisodeRequest(
    world="E1", task="", start=(-8.0, -8.0, 0.0), goals=[(8.0, -8.0)], params_toml=params_toml(StackParams())
)
# How soon after the kill the sim must apply zero [s], whichever service dies: command silence trips
# the watchdogs, and the monitor stops the robot the moment a service of its chain loses liveliness.
KILLED = ("tracker", "monitor", "mpc", "odom_bridge", "mapper", "planner")


@pytest.mark.timeout(600)  # six restarts: about 90 s on a quiet machine, several minutes on a loaded one
def test_each_service_killed_mid_mission_stops_the_robot_restarts_and_the_mission_completes(stack: Stack) -> None:
    mission = start_mission(stack, LONG_RUN)
    stack.supervise_for(60.0, until=lambda: stack.moving(time.monotonic() - 1.0))
    kills: list[tuple[str, int, float, int]] = []  # (service, killed tick, wall, old pid)
    for name in KILLED:
        old_pid = stack.bus.health[name].pid
        killed_at, tick = time.monotonic(), stack.bus.tick
        os.kill(old_pid, signal.SIGKILL)
        kills.append((name, tick, killed_at, old_pid))
        # Restarted (a new pid reports) and driving again before the next kill.
        stack.supervise_for(
            45.0,
            until=lambda n=name, p=old_pid, t=killed_at: (
                stack.bus.health[n].pid != p and stack.moving(time.monotonic() - 0.5) and time.monotonic() > t + 2.0
            ),
        )
        assert stack.bus.health[name].pid != old_pid, f"{name} was not restarted"
    stack.supervise_for(200.0, until=lambda: not mission.empty())
    result = mission.get(timeout=1.0)
    assert isinstance(result, EpisodeResult), result
    assert result.success and not result.collision, result.stack_failure
    applied = np.asarray(result.commands)
    for name, tick, _, _ in kills:
        zero = next(k for k in range(tick, len(applied)) if not applied[k].any())
        print(f"killed {name}: the sim applied zero {(zero - tick) * TICK_S:.2f} s later")
        # One tick of slack for the clock sample the test read, one for the tick the zero lands in.
        assert (zero - tick) * TICK_S <= STOP_WITHIN_S + 2 * TICK_S, (name, zero - tick)
    # While the monitor was down, nothing reached cmd_vel although the tracker kept commanding.
    _, _, monitor_killed, _ = next(k for k in kills if k[0] == "monitor")
    back = min(at for at, c in stack.bus.cmd_vel if at > monitor_killed + 0.05)
    assert back - monitor_killed > 0.5  # a restart takes a while
    assert stack.bus.arrivals(stack.bus.cmd_vel, monitor_killed + 0.05, back) == []
    assert len(stack.bus.arrivals(stack.bus.cmd_raw, monitor_killed + 0.05, back)) > 5


def _wait(predicate: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if callable(predicate) and predicate():
            return True
        time.sleep(0.1)
    return False


def test_a_frozen_service_is_flagged_hung_killed_and_restarted_by_navstack_up(endpoint: str, tmp_path: Path) -> None:
    keys = StackKeys("hungtest")
    argv = [sys.executable, "-m", "navstack.cli", "up", "--profile", "sim", "--namespace", keys.namespace]
    up = subprocess.Popen(
        [*argv, "--zenoh-listen", endpoint, "--log-dir", str(tmp_path)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    stopped: int | None = None
    try:
        time.sleep(1.0)
        session = peer(endpoint)
        bus = Bus()
        bus.listen(session, keys)
        assert _wait(lambda: {"planner", SUPERVISOR} <= set(bus.health), 60.0), sorted(bus.health)
        stopped = bus.health["planner"].pid
        beats = bus.health["planner"].heartbeat
        assert _wait(lambda: bus.health["planner"].heartbeat > beats, 5.0)  # it beats while idle
        os.kill(stopped, signal.SIGSTOP)
        assert _wait(lambda: "planner" in bus.health[SUPERVISOR].hung, HUNG_AFTER_S + 15.0)
        assert _wait(lambda: bus.health["planner"].pid != stopped, 30.0)
        assert _wait(lambda: "planner" not in bus.health[SUPERVISOR].hung, 10.0)
        assert bus.health[SUPERVISOR].counts.get("hung_planner") == 1
        session.close()
    finally:
        if stopped is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(stopped, signal.SIGCONT)
        up.send_signal(signal.SIGINT)
        output = up.communicate(timeout=30)[0].decode()
    assert up.returncode == 0, output
    assert "planner" in output and "hung" in output


@pytest.fixture
def monitor(
    endpoint: str, router: zenoh.Session, tmp_path: Path
) -> Iterator[tuple[zenoh.Session, StackKeys, Bus, Path]]:
    """The monitor process alone, fed by the test as the tracker, odometry and LiDAR (the test holds
    the liveliness tokens of the chain it plays, as the real services would)."""
    keys = StackKeys("blindtest")
    argv = [sys.executable, "-m", "services.monitor", "--namespace", keys.namespace, "--connect", endpoint]
    log = open(tmp_path / "monitor.log", "wb")  # noqa: SIM115 - closed below
    process = subprocess.Popen([*argv, "--realtime"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    session = peer(endpoint)
    bus = Bus()
    bus.listen(session, keys)
    tokens = {name: session.liveliness().declare_token(keys.alive(name)) for name in CHAIN}
    try:
        assert AliveWatcher(session, keys).wait_for(["monitor"], 30.0) == set()
        yield session, keys, bus, tmp_path / "monitor.log", tokens
    finally:
        process.terminate()
        process.wait(10)
        log.close()
        session.close()


def _scan(rng: np.random.Generator) -> np.ndarray:
    """A plausible scan around (0, 0): ground returns and a distant wall, nothing near."""
    ground = np.column_stack([rng.uniform(-3, 3, (800, 2)), np.zeros(800)])
    wall = np.column_stack([np.full(200, 8.0), rng.uniform(-4, 4, 200), rng.uniform(0.1, 1.0, 200)])
    return np.vstack([ground, wall])


_SCANS = {  # kinds of scan a broken or masked sensor gives, from a good one
    "good": lambda points: points,
    "empty": lambda points: np.empty((0, 3)),
    "left masked": lambda points: points[points[:, 1] < 0.0],  # half the field of view: no returns
    "all max range": lambda points: 30.0 * points / np.linalg.norm(points, axis=1, keepdims=True).clip(1e-6),
    "all at the sensor": lambda points: np.tile([0.28, 0.0, 0.3], (len(points), 1)),  # zero-range no-returns
    "walker": lambda points: np.vstack([points, _walker(time.monotonic())]),
}


def _walker(now: float) -> np.ndarray:
    """A person 3 m ahead walking across at 0.6 m/s (from y = -2.4 to 2.4, then again)."""
    y = -2.4 + 0.6 * (now % 8.0)
    angle = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    return np.column_stack([3.0 + 0.25 * np.cos(angle), y + 0.25 * np.sin(angle), np.full(24, 0.8)])


NAN_CLOUD = PointCloud.model_construct(
    header=Header(stamp=0.0), count=500, data=np.full((500, 3), np.nan, dtype="<f4").tobytes()
)


def _feed(session: zenoh.Session, keys: StackKeys, rng: np.random.Generator, seconds: float, cloud: str) -> float:
    """20 Hz pose and commands, 10 Hz clouds of the given kind; returns when it started."""
    started = time.monotonic()
    k = 0
    while time.monotonic() < started + seconds:
        header = Header(stamp=time.time(), frame_id="map")
        session.put(keys.pose, encode(Pose2D(header=header, x=0.0, y=0.0, psi=0.0)))
        if k % 2 == 0:
            if cloud == "nan":
                session.put(keys.cloud, encode(NAN_CLOUD))  # refused by the codec: no fresh scan
            else:
                points = _SCANS[cloud](_scan(rng))
                session.put(keys.cloud, encode(PointCloud.from_points(header, points)))
        session.put(keys.cmd_raw, encode(VelocityCommand(header=header, vx=0.5, vy=0.0, omega=0.1)))
        k += 1
        time.sleep(0.05)
    return started


def test_blind_scans_all_nan_or_empty_command_zero_and_log_once(
    monitor: tuple[zenoh.Session, StackKeys, Bus, Path, dict[str, zenoh.LivelinessToken]],
) -> None:
    session, keys, bus, log, _ = monitor
    rng = np.random.default_rng(0)

    def feed(seconds: float, cloud: str) -> float:
        return _feed(session, keys, rng, seconds, cloud)

    def out(since: float, until: float) -> list[tuple[tuple[float, float, float], str]]:
        return [((c.vx, c.vy, c.omega), c.reason) for c in bus.arrivals(bus.cmd_vel, since, until)]

    def passes(since: float) -> None:
        """A clear scan: commands pass unchanged (a starved feeder may also trip a stale or
        watchdog zero on a loaded machine, never a blind one)."""
        seen = out(since + 0.5, since + 1.5)
        assert ((0.5, 0.0, 0.1), "") in seen and not any("blind" in reason for _, reason in seen), seen

    passes(feed(1.5, "good"))
    for kind, why in (("empty", "blind scan"), ("nan", "stale"), ("empty", "blind scan")):
        blind = feed(2.5, kind)
        seen = out(blind + 1.0, blind + 2.5)  # the last good scan is stale 0.5 s on (late on a loaded host)
        assert seen and {command for command, _ in seen} == {(0.0, 0.0, 0.0)}, kind
        assert any(why in reason for _, reason in seen), seen
        passes(feed(1.5, "good"))
    assert _wait(lambda: bus.health.get("monitor") is not None, 3.0)
    time.sleep(1.2)
    counts = bus.health["monitor"].counts
    assert counts["blind_episodes"] == 2 and counts["blind_scans"] >= 10  # two empty stretches
    assert counts["stale_stops"] >= 5  # the NaN stretch: no valid scan arrives
    assert bus.health["monitor"].bad_messages >= 10
    assert log.read_text().count("blind: scan") == 1  # logged once, not once per scan or stretch


def test_a_chain_service_losing_liveliness_stops_commands_at_once_until_it_returns(
    monitor: tuple[zenoh.Session, StackKeys, Bus, Path, dict[str, zenoh.LivelinessToken]],
) -> None:
    session, keys, bus, _, tokens = monitor
    rng = np.random.default_rng(1)
    clear = _feed(session, keys, rng, 1.5, "good")
    assert ((0.5, 0.0, 0.1), "") in [((c.vx, c.vy, c.omega), c.reason) for c in bus.arrivals(bus.cmd_vel, clear + 0.5)]
    tokens.pop("mapper").undeclare()  # the mapper dies: the tracker would go on following an old plan
    gone = _feed(session, keys, rng, 1.5, "good")
    seen = bus.arrivals(bus.cmd_vel, gone + 0.1)
    assert seen and all((c.vx, c.vy, c.omega) == (0.0, 0.0, 0.0) for c in seen), seen
    assert "monitor: mapper not alive" in {c.reason for c in seen}
    tokens["mapper"] = session.liveliness().declare_token(keys.alive("mapper"))  # restarted
    back = _feed(session, keys, rng, 1.5, "good")
    assert ((0.5, 0.0, 0.1), "") in [((c.vx, c.vy, c.omega), c.reason) for c in bus.arrivals(bus.cmd_vel, back + 0.5)]


def test_a_death_that_loses_a_lockstep_task_makes_run_exit_1_naming_the_service_and_its_log(
    endpoint: str, tmp_path: Path
) -> None:
    argv = [sys.executable, "-m", "navstack.cli", "run", "--world", "E1", "--start=-8,-8,0", "--goal=8,-8"]
    run = subprocess.Popen(
        [*argv, "--zenoh-listen", endpoint, "--log-dir", str(tmp_path), "--namespace", "losttest"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    keys = StackKeys("losttest")
    try:
        time.sleep(1.0)
        session = peer(endpoint)
        bus = Bus()
        bus.listen(session, keys)
        assert _wait(lambda: bus.tick >= 40 and "mpc" in bus.health, 120.0), "the episode did not start"
        os.kill(bus.health["mpc"].pid, signal.SIGKILL)  # in lock-step the episode cannot go on
        stdout, stderr = run.communicate(timeout=120)
        session.close()
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 1, stdout + stderr
    line = next(line for line in stderr.splitlines() if "mpc (exit -9)" in line)
    assert "lost" in line and str(tmp_path / "losttest") in line and "/mpc.log" in line  # this run's own folder
    assert "no cmd_vel for tick" in stderr


def _feed_stamped(
    session: zenoh.Session,
    keys: StackKeys,
    rng: np.random.Generator,
    seconds: float,
    commands: Callable[[float], list[tuple[float, float]]],
    cloud_stamp: Callable[[float], float] = lambda now: now,
) -> float:
    """Like ``_feed`` with good scans, but commands (stamp, vx) and clouds stamped by the given
    functions of the wall clock now (several commands: sent in that order)."""
    started = time.monotonic()
    k = 0
    while time.monotonic() < started + seconds:
        now = time.time()
        session.put(keys.pose, encode(Pose2D(header=Header(stamp=now), x=0.0, y=0.0, psi=0.0)))
        if k % 2 == 0:
            session.put(keys.cloud, encode(PointCloud.from_points(Header(stamp=cloud_stamp(now)), _scan(rng))))
        for stamp, vx in commands(now):
            header = Header(stamp=stamp, frame_id="base_link")
            session.put(keys.cmd_raw, encode(VelocityCommand(header=header, vx=vx, vy=0.0, omega=0.1)))
        k += 1
        time.sleep(0.05)
    return started


def test_stale_future_or_replayed_commands_and_a_frozen_scan_never_pass_as_motion(
    monitor: tuple[zenoh.Session, StackKeys, Bus, Path, dict[str, zenoh.LivelinessToken]],
) -> None:
    session, keys, bus, _, _ = monitor
    rng = np.random.default_rng(2)

    def passed(since: float, until: float = np.inf) -> set[float]:
        """The vx of the moving commands the monitor let out from ``since`` on."""
        seen = bus.arrivals(bus.cmd_vel, since, until)
        assert seen, "the monitor answered nothing"
        return {c.vx for c in seen if (c.vx, c.vy, c.omega) != (0.0, 0.0, 0.0)}

    fresh = _feed_stamped(session, keys, rng, 1.5, lambda now: [(now, 0.5)])
    assert passed(fresh + 0.5) == {0.5}, "fresh commands on a fresh scan pass"
    for name, commands in (
        ("replayed old", lambda now: [(now - 5.0, 0.3)]),
        ("future", lambda now: [(now + 5.0, 0.3)]),
        ("stamped 0", lambda now: [(0.0, 0.3)]),
        ("replayed just after a fresh one", lambda now: [(now, 0.5), (now - 0.2, 0.3)]),
    ):
        start = _feed_stamped(session, keys, rng, 1.5, commands)
        assert 0.3 not in passed(start + 0.1, start + 1.5), name
    frozen_at = time.time()
    frozen = _feed_stamped(session, keys, rng, 2.0, lambda now: [(now, 0.5)], cloud_stamp=lambda now: frozen_at)
    assert passed(frozen + 1.0, frozen + 2.0) == set(), "a scan whose stamp stands still goes stale"
    assert _wait(lambda: bus.health.get("monitor") is not None, 3.0)
    time.sleep(1.2)
    counts = bus.health["monitor"].counts
    assert counts["stale_commands"] >= 20 and counts["unordered_cmd_raw"] >= 5 and counts["stale_stops"] >= 5
    back = _feed_stamped(session, keys, rng, 1.5, lambda now: [(now, 0.5)])
    assert passed(back + 0.5) == {0.5}, "fresh input again: commands pass again"


def test_the_monitor_counts_the_moving_returns_it_tracks(
    monitor: tuple[zenoh.Session, StackKeys, Bus, Path, dict[str, zenoh.LivelinessToken]],
) -> None:
    # A static scan has no movers; a person walking across it is tracked and counted in health
    # (mover_scans: scans with any moving cluster, movers_seen: clusters summed over scans).
    session, keys, bus, _, _ = monitor
    rng = np.random.default_rng(4)

    def counts() -> dict[str, int]:
        assert _wait(lambda: bus.health.get("monitor") is not None, 3.0)
        time.sleep(1.2)  # the next health report covers the feed
        return bus.health["monitor"].counts

    _feed(session, keys, rng, 2.0, "good")
    assert counts().get("mover_scans", 0) == 0
    _feed(session, keys, rng, 3.0, "walker")
    after = counts()
    assert after.get("mover_scans", 0) >= 5 and after.get("movers_seen", 0) >= after["mover_scans"]


@pytest.mark.parametrize("kind", ["left masked", "all max range", "all at the sensor"])
def test_a_partly_masked_or_no_return_scan_is_no_free_space_ahead(
    monitor: tuple[zenoh.Session, StackKeys, Bus, Path, dict[str, zenoh.LivelinessToken]], kind: str
) -> None:
    """Each of these scans kept more than a quarter of the usual returns (or only no-returns that
    looked like returns), so the whole-scan blindness let the command (forward, turning left) pass."""
    session, keys, bus, _, _ = monitor
    rng = np.random.default_rng(3)
    clear = _feed(session, keys, rng, 1.5, "good")
    assert (0.5, 0.0, 0.1) in {(c.vx, c.vy, c.omega) for c in bus.arrivals(bus.cmd_vel, clear + 0.5)}
    masked = _feed(session, keys, rng, 2.0, kind)
    seen = bus.arrivals(bus.cmd_vel, masked + 0.3, masked + 2.0)
    assert seen and {(c.vx, c.vy, c.omega) for c in seen} == {(0.0, 0.0, 0.0)}, kind
    assert {c.reason for c in seen} & {"monitor: blind sector ahead", "monitor: blind scan"}
    back = _feed(session, keys, rng, 1.5, "good")
    assert (0.5, 0.0, 0.1) in {(c.vx, c.vy, c.omega) for c in bus.arrivals(bus.cmd_vel, back + 0.5)}


def test_a_command_beyond_the_robot_box_is_clipped_before_it_is_checked(
    monitor: tuple[zenoh.Session, StackKeys, Bus, Path, dict[str, zenoh.LivelinessToken]],
) -> None:
    """1e6 m/s swept at 0.05 s steps leaps 5e4 m between poses, over any wall: the monitor let it
    out unchanged. Clipped to the box (limits.vx_max 1.0), it is checked along the real path."""
    session, keys, bus, _, _ = monitor
    start = _feed_stamped(session, keys, np.random.default_rng(4), 1.5, lambda now: [(now, 1e6)])
    seen = bus.arrivals(bus.cmd_vel, start + 0.5)
    assert seen and max(c.vx for c in seen) <= StackParams().limits.vx_max
    assert (1.0, 0.0, 0.1) in {(c.vx, c.vy, c.omega) for c in seen}  # the far wall: the clipped command passes
    assert {c.intervention for c in seen if c.vx > 0.0} == {"slow"}


@pytest.mark.integration
def test_the_real_time_sim_does_not_move_on_a_command_that_aged_on_its_way(
    router: zenoh.Session, endpoint: str
) -> None:
    """A monitor frozen between its check and its publish sends, on waking, a command judged on
    input a second old; the sim (as the robot's adapter) takes it as a stop."""
    keys = StackKeys("agedcmd")
    argv = [sys.executable, "-m", "services.sim", "--namespace", keys.namespace, "--connect", endpoint]
    sim = subprocess.Popen(
        [*argv, "--realtime", "--mode", "live", "--world", "E2", "--start=-7.2,0,0"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    poses: list[Pose2D] = []
    subscriber = router.declare_subscriber(keys.odom_raw, lambda s: poses.append(decode(s.payload.to_bytes(), Pose2D)))

    def drive(seconds: float, age_s: float) -> float:
        """Forward commands at 20 Hz, stamped ``age_s`` before they are sent; how far the robot went."""
        before = poses[-1].x
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            header = Header(stamp=time.time() - age_s, frame_id="base_link")
            router.put(keys.cmd_vel, encode(VelocityCommand(header=header, vx=0.4, vy=0.0, omega=0.0)))
            time.sleep(0.05)
        time.sleep(0.3)
        return poses[-1].x - before

    try:
        assert _wait(lambda: len(poses) > 20, 60.0), "the live sim published no odometry"
        assert abs(drive(1.0, age_s=1.2)) < 0.01, "a command 1.2 s old moved the robot"
        assert drive(1.0, age_s=0.0) > 0.2, "fresh commands drive"
    finally:
        subscriber.undeclare()
        sim.terminate()
        sim.wait(10)
