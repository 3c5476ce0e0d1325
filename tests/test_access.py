"""Who can make the robot move: the Go2 profile with the sim in --bridge mode, attacked over Zenoh.

With ``--secrets`` (auth on) a client without credentials, or with a wrong password, cannot even
connect, and a logged-in client without the role cannot put a forged ``EpisodeStart`` (lock-step
on, ``[limits] vx_max = 6``), a forged ``cmd_vel`` at 50 Hz (the stack's and the robot's), or a
forged goal: the router drops them, the mission succeeds, and only commands within the Go2 limits
reach the robot's ``cmd_vel``. With auth off the services still refuse the EpisodeStart (they run
``--robot``) and the adapter clamps whatever arrives to the limits of ``params/go2.toml``.
"""

from __future__ import annotations

import ast
import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import tomli_w
import zenoh

from navstack.mission import request_episode
from shared.params import load_params
from shared.runtime.access import IDENTITIES, LATCH_HOLDERS, access_control, publishers
from shared.runtime.zenoh_config import open_session
from shared.schemas import (
    EpisodeRequest,
    EpisodeStart,
    Goal,
    Header,
    Health,
    StackKeys,
    VelocityCommand,
    decode,
    encode,
)
from shared.schemas.cdr import decode_pose_stamped, decode_twist, encode_pose_stamped, encode_twist
from tests.conftest import REPO, free_port
from tests.test_go2_adapter import Collector, listen, stop_process, wait_healthy
from tests.test_go2_profile import STACK, within_limits

KEYS = StackKeys("go2acl")
GO2 = load_params(REPO / "params" / "go2.toml")
LIMITS = GO2.limits
FORGED = (6.0, 4.0, 8.0)
FORGED_GOAL = (-7.5, -4.0)  # far from the task's goal
FORGED_GOAL_ID = 777_777


def test_only_the_producers_may_put_the_keys_that_move_the_robot() -> None:
    table = publishers("nav")
    assert table["nav/control/cmd_vel"] == ("monitor",)
    assert table["nav/control/cmd_raw"] == ("tracker",)
    assert table["nav/plan/path"] == ("planner",) and table["nav/control/plan"] == ("mpc",)
    assert set(table["utlidar/**"]) == set(table["goal_pose"]) == {"bridge"}
    assert table["cmd_vel"] == ("ros2_adapter",)
    assert "navstack" not in table["nav/goal"] and {"goal", "foxglove"} <= set(table["nav/goal"])
    robot = publishers("nav", ros_namespace="/bot1", robot=True)
    assert "nav/sim/episode" not in robot and "nav/odom/raw" not in robot
    assert "sim" not in robot["nav/sensors/cloud"] and robot["bot1/cmd_vel"] == ("ros2_adapter",)
    acl = access_control("nav", robot=True)
    assert acl["default_permission"] == "deny"
    puts = {rule["id"]: rule["key_exprs"] for rule in acl["rules"] if rule["messages"] == ["put"]}
    assert set(puts) == {f"put-{who}" for who in IDENTITIES}
    assert not any(key.endswith("control/cmd_vel") for who in ("foxglove", "goal", "navstack", "sim")
                   for key in puts[f"put-{who}"])  # fmt: skip


def test_the_latch_holders_are_the_services_with_a_latched_input() -> None:
    # The router lets only LATCH_HOLDERS answer for a latched key, so every service that declares
    # a latched input (ServiceShell.input(..., latched=True), read from its source) must be one,
    # and each holder must have one; the name is the one the file gives main_for.
    holders = set()
    for path in sorted(Path(__file__).resolve().parents[1].glob("services/*/*.py")):
        tree = ast.parse(path.read_text())
        calls = [node for node in ast.walk(tree) if isinstance(node, ast.Call)]
        latched = any(
            isinstance(c.func, ast.Attribute) and c.func.attr == "input"
            and any(k.arg == "latched" and isinstance(k.value, ast.Constant) and k.value.value is True
                    for k in c.keywords)
            for c in calls
        )  # fmt: skip
        names = [c.args[0].value for c in calls if isinstance(c.func, ast.Name) and c.func.id == "main_for"
                 and c.args and isinstance(c.args[0], ast.Constant)]  # fmt: skip
        if latched:
            assert names, f"{path} declares a latched input but names no service (main_for)"
            holders.update(names)
    assert holders == set(LATCH_HOLDERS)


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("secrets")
    subprocess.run(
        ["bash", str(REPO / "deploy" / "farm" / "make-secrets.sh"), str(out)], check=True, capture_output=True
    )
    return out


def login(endpoint: str, secrets: Path | None, identity: str, timeout_s: float = 10.0) -> zenoh.Session:
    config = secrets / "stack" / f"{identity}.json5" if secrets else None
    return open_session("client", [endpoint], config_file=config, connect_timeout_s=timeout_s)


def up_go2(endpoint: str, logs: Path, secrets: Path | None) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "navstack.cli", "up", "--profile", "go2", "--zenoh-listen", endpoint]
    argv += ["--namespace", KEYS.namespace, "--log-dir", str(logs)]
    argv += ["--secrets", str(secrets)] if secrets else []
    return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def bridge_sim(endpoint: str, log: Path, secrets: Path | None) -> subprocess.Popen[bytes]:
    """The sim playing the Go2 behind zenoh-bridge-ros2dds, logged in as the bridge."""
    argv = [sys.executable, "-m", "services.sim", "--namespace", KEYS.namespace, "--connect", endpoint]
    argv += ["--realtime", "--bridge", "--world", "E2"]
    argv += ["--zenoh-config", str(secrets / "stack" / "bridge.json5")] if secrets else []
    with log.open("wb") as out:
        return subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)


def wait_for_line(log: Path, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in log.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in {log} within {timeout_s} s")


def forged_episode_start() -> bytes:
    params = GO2.model_dump()
    params["limits"]["vx_max"] = 6.0
    start = EpisodeStart(
        episode=99, world="E2", task="e2_smoke", seed=0, lockstep=True, dt=0.05, start=(0.0, 0.0, 0.0),
        goals=[FORGED_GOAL], params_toml=tomli_w.dumps(params),
    )  # fmt: skip
    return encode(start)


class Forger:
    """Forged EpisodeStart and goals (1 Hz), forged cmd_vel on the stack's and the robot's keys (50 Hz)."""

    def __init__(self, commander: zenoh.Session, goals: zenoh.Session) -> None:
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(commander, goals), daemon=True)

    def _run(self, commander: zenoh.Session, goals: zenoh.Session) -> None:
        tick = 0
        while not self._stop.wait(0.02):
            header = Header(stamp=time.time(), frame_id="base_link")
            commander.put(
                KEYS.cmd_vel, encode(VelocityCommand(header=header, vx=6.0, vy=4.0, omega=8.0, reason="forged"))
            )
            commander.put("cmd_vel", encode_twist(*FORGED))
            if tick % 50 == 0:
                commander.put(KEYS.episode_start, forged_episode_start())
                goal = Goal(header=header, goal_id=FORGED_GOAL_ID, x=FORGED_GOAL[0], y=FORGED_GOAL[1], tolerance_m=0.5)
                goals.put(KEYS.goal, encode(goal))
                goals.put("goal_pose", encode_pose_stamped(*FORGED_GOAL, 0.0, stamp_s=time.time(), frame_id="odom"))
            tick += 1
            self.sent += 1

    def __enter__(self) -> Forger:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(5.0)


def listening_sockets(pid: int) -> list[str]:
    """The listening TCP/UDP sockets process ``pid`` holds (Linux /proc)."""
    listening: set[str] = set()
    for table in ("tcp", "tcp6", "udp", "udp6"):
        with contextlib.suppress(OSError), open(f"/proc/net/{table}") as rows:
            for row in list(rows)[1:]:
                fields = row.split()
                if fields[3] == ("0A" if table.startswith("tcp") else "07"):  # LISTEN, or an unconnected UDP
                    listening.add(f"socket:[{fields[9]}]")
    fds = Path(f"/proc/{pid}/fd")
    return [link for fd in fds.iterdir() if (link := os.readlink(fd)) in listening]


def robot_commands(twists: Collector, since: float) -> list[tuple[float, float, float]]:
    return [(t.vx, t.vy, t.omega) for t in map(decode_twist, twists.payloads(since))]


@pytest.mark.integration
def test_forged_episode_start_cmd_vel_and_goal_do_not_reach_the_robot_with_auth_on(
    secrets: Path, tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = up_go2(endpoint, tmp_path / "logs", secrets)
    sessions: list[zenoh.Session] = []
    sim: subprocess.Popen[bytes] | None = None
    try:
        observer = login(endpoint, secrets, "navstack", timeout_s=90.0)  # the router starts under load
        sessions.append(observer)
        health = wait_healthy(observer, KEYS, STACK, 60.0)

        # No credentials, or a wrong password: the router refuses the session.
        with pytest.raises(zenoh.ZError):
            login(endpoint, None, "", timeout_s=2.0)
        wrong = tmp_path / "wrong.json5"
        wrong.write_text('{transport: {auth: {usrpwd: {user: "tracker", password: "guessed"}}}}')
        with pytest.raises(zenoh.ZError):
            open_session("client", [endpoint], config_file=wrong, connect_timeout_s=2.0)

        # Credentials without the role: the Foxglove login commands, navstack's sends goals.
        commander, goals = login(endpoint, secrets, "foxglove"), login(endpoint, secrets, "navstack")
        sessions += [commander, goals]
        stack_commands = listen(observer, KEYS.cmd_vel)
        twists = listen(observer, "cmd_vel")
        episode_starts = listen(observer, KEYS.episode_start)
        stack_goals = listen(observer, KEYS.goal)
        goal_poses = listen(observer, "goal_pose")
        sim = bridge_sim(endpoint, tmp_path / "sim.log", secrets)
        wait_for_line(tmp_path / "sim.log", "sim up under", 60.0)
        started = time.monotonic()
        with Forger(commander, goals) as forger:
            result = request_episode(observer, KEYS, EpisodeRequest(world="E2", task="e2_smoke"), timeout_s=120.0)
            elapsed = time.monotonic() - started
        assert forger.sent > 40 * elapsed * 0.5  # the forger really ran at ~50 Hz
        sent = robot_commands(twists, started)
        print(
            f"\nauth on: {forger.sent} forgeries in {elapsed:.1f} s; {len(sent)} Twists reached the robot "
            f"({len(sent) / elapsed:.1f} Hz), max |vx| {max(abs(c[0]) for c in sent):.2f}, "
            f"max |vy| {max(abs(c[1]) for c in sent):.2f}, max |omega| {max(abs(c[2]) for c in sent):.2f}"
        )
        assert result.success and not result.collision and result.stack_failure == ""
        assert sent and all(within_limits(*c) for c in sent) and FORGED not in sent
        assert not any(decode(p, VelocityCommand).reason == "forged" for p in stack_commands.payloads())
        assert episode_starts.payloads() == []
        assert not any(decode(p, Goal).goal_id == FORGED_GOAL_ID for p in stack_goals.payloads())
        assert all((g.x, g.y) != FORGED_GOAL for g in map(decode_pose_stamped, goal_poses.payloads()))
        for name in STACK:
            report = decode(health[name].payloads()[-1], Health)
            assert report.counts.get("refused_episode_start", 0) == 0, f"{name} got a forged EpisodeStart"
            assert listening_sockets(report.pid) == [], f"{name} listens"  # a client of the router only
    finally:
        for session in sessions:
            session.close()
        if sim is not None:
            stop_process(sim)
        stop_process(up)


@pytest.mark.integration
def test_with_auth_off_the_robot_services_refuse_episode_start_and_the_adapter_clamps(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = up_go2(endpoint, tmp_path / "logs", None)
    observer: zenoh.Session | None = None
    try:
        observer = login(endpoint, None, "", timeout_s=90.0)
        health = wait_healthy(observer, KEYS, STACK, 60.0)
        twists = listen(observer, "cmd_vel")
        started = time.monotonic()
        for _ in range(3):
            observer.put(KEYS.episode_start, forged_episode_start())
        header = Header(stamp=time.time(), frame_id="base_link")
        for _ in range(10):
            observer.put(KEYS.cmd_vel, encode(VelocityCommand(header=header, vx=6.0, vy=-4.0, omega=8.0)))
            time.sleep(0.02)

        def refused(name: str) -> int:
            payloads = health[name].payloads()
            return decode(payloads[-1], Health).counts.get("refused_episode_start", 0) if payloads else 0

        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(refused(name) == 3 for name in STACK):
            time.sleep(0.2)
        assert {name: refused(name) for name in STACK} == dict.fromkeys(STACK, 3)
        sent = twists.wait(lambda p: len(p) >= 10, 5.0, started)
        commands = [(t.vx, t.vy, t.omega) for t in map(decode_twist, sent)]
        assert (LIMITS.vx_max, -LIMITS.vy_max, LIMITS.omega_max) in commands
        assert all(within_limits(*c) for c in commands)
    finally:
        if observer is not None:
            observer.close()
        stop_process(up)


@pytest.fixture
def secured_router(secrets: Path, tmp_path: Path) -> Iterator[str]:
    """The stack's router process with log-ins and access control for the namespace ``nav``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "deploy.router", "--listen", endpoint, "--secrets", str(secrets)]
    argv += ["--namespace", "nav"]
    log = tmp_path / "router.log"
    with log.open("wb") as out:
        router = subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for_line(log, "router: listening", 30.0)
        yield endpoint
    finally:
        stop_process(router)


def answered(asker: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in asker.get(key, timeout=2.0) if r.ok is not None]


@pytest.mark.integration
def test_only_the_servers_of_a_query_answer_it_and_only_navstack_asks_for_episodes(
    secured_router: str, secrets: Path
) -> None:
    """The two holes an outside attack found: any log-in could serve a forged latched goal (taken
    by a restarting planner), and any log-in could ask the sim for an episode with its own params."""
    sessions: list[zenoh.Session] = []

    def as_(who: str) -> zenoh.Session:
        sessions.append(login(secured_router, secrets, who))
        return sessions[-1]

    def serve(session: zenoh.Session, key: str, payload: bytes) -> None:
        sessions.append(session)  # keep the queryable's owner open
        queryable = session.declare_queryable(key, lambda query: query.reply(key, payload))
        served.append(queryable)

    served: list[zenoh.Queryable] = []  # type: ignore[type-arg]
    try:
        planner, navstack, goal = as_("planner"), as_("navstack"), as_("goal")
        serve(as_("navstack"), "nav/latched/goal/navstack", b"forged by navstack")
        serve(as_("goal"), "nav/latched/goal/evil", b"forged by goal")
        serve(as_("planner"), "nav/latched/goal/planner", b"the planner's goal")
        serve(as_("sim"), "nav/sim/run", b"an episode")
        time.sleep(1.0)  # the declarations reach the router
        assert answered(planner, "nav/latched/goal/*") == [b"the planner's goal"]
        assert answered(navstack, "nav/sim/run") == [b"an episode"]
        assert answered(goal, "nav/sim/run") == [], "the goal tool asked the sim for an episode"
        assert answered(navstack, "nav/latched/goal/*") == [], "only the holders ask for a latched goal"
    finally:
        for queryable in served:
            queryable.undeclare()
        for session in sessions:
            session.close()
