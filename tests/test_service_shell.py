"""The service shell's one way with bad input, on a real mpc process through a real Zenoh router:
malformed payloads are counted in health and logged once per stretch, an episode whose handler
fails (params the MPC cannot be built with) is answered ``Ready(error=...)``, and the process
keeps serving the next episode. A stop whose close hangs is cut off. A tick_only loop runs first
in lock-step, on its own inputs, and never on the wall clock."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import tomli_w
import zenoh

from shared.params import StackParams
from shared.runtime.service import CLOSE_LIMIT_S, Loop, ServiceShell, parse_service_args, service_parser
from shared.schemas import EpisodeStart, Header, Health, Pose2D, Ready, StackKeys, decode, encode
from tests.conftest import REPO, peer
from tests.test_go2_adapter import Collector, listen, stop_process, wait_healthy

pytestmark = pytest.mark.integration

KEYS = StackKeys("shelltest")


@dataclass
class MpcRig:
    session: zenoh.Session
    health: Collector
    ready: Collector
    process: subprocess.Popen[bytes]
    log: Path


@pytest.fixture
def mpc(endpoint: str, router: zenoh.Session, tmp_path: Path) -> Iterator[MpcRig]:
    log = tmp_path / "mpc.log"
    argv = [sys.executable, "-m", "services.mpc", "--namespace", KEYS.namespace, "--connect", endpoint]
    with log.open("wb") as out:
        process = subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    session = peer(endpoint)
    try:
        ready = listen(session, KEYS.ready("mpc"))
        health = wait_healthy(session, KEYS, ["mpc"], 60.0)["mpc"]
        yield MpcRig(session, health, ready, process, log)
    finally:
        stop_process(process)
        session.close()


def episode_start(episode: int, params: StackParams | None = None) -> bytes:
    toml = tomli_w.dumps(params.model_dump()) if params is not None else ""
    start = EpisodeStart(
        episode=episode, world="E1", task="e1_smoke", seed=0, lockstep=True, dt=0.05, start=(0.0, 0.0, 0.0),
        goals=[(1.0, 0.0)], params_toml=toml,
    )  # fmt: skip
    return encode(start)


def answer(rig: MpcRig, episode: int) -> Ready:
    def answered(payloads: list[bytes]) -> bool:
        return any(decode(p, Ready).episode == episode for p in payloads)

    replies = [decode(p, Ready) for p in rig.ready.wait(answered, 30.0)]
    mine = [r for r in replies if r.episode == episode]
    assert mine, f"no Ready for episode {episode}"
    return mine[0]


def newest_health(rig: MpcRig, accept: Callable[[Health], bool] | None = None) -> Health:
    def good(payloads: list[bytes]) -> bool:
        return bool(payloads) and (accept is None or accept(decode(payloads[-1], Health)))

    payloads = rig.health.wait(good, 10.0)
    assert payloads, "no health"
    return decode(payloads[-1], Health)


def test_malformed_input_is_counted_and_logged_once_per_stretch(mpc: MpcRig) -> None:
    before = newest_health(mpc)
    for _ in range(5):
        mpc.session.put(KEYS.pose, b"\x00\xffnot msgpack at all")
    newest_health(mpc, lambda h: h.bad_messages >= before.bad_messages + 5)
    mpc.session.put(KEYS.path, encode(Health(service="x", pid=1, stamp=0.0, uptime_s=0.0)))  # a valid, wrong model
    after = newest_health(mpc, lambda h: h.bad_messages >= before.bad_messages + 6)
    assert after.bad_messages == before.bad_messages + 6
    assert after.counts["bad_messages"] == after.bad_messages
    assert "PathMsg" in after.last_error and KEYS.path in after.last_error
    text = mpc.log.read_text(errors="replace")
    assert text.count(f"{KEYS.pose}: not msgpack") == 1  # five in one stretch: one line
    assert text.count(f"{KEYS.path}: PathMsg") == 1
    assert mpc.process.poll() is None


def test_a_failing_episode_answers_ready_with_the_error_and_the_service_goes_on(mpc: MpcRig) -> None:
    # Params with an inf no longer load (ParamsError naming the key), so the episode is refused
    # before its handlers run; the guard answers Ready(error=...) and the service keeps serving.
    params = StackParams()
    bad = tomli_w.dumps(params.model_dump() | {"limits": params.limits.model_dump() | {"vx_max": float("inf")}})
    start = EpisodeStart(
        episode=1, world="E1", task="e1_smoke", seed=0, lockstep=True, dt=0.05, start=(0.0, 0.0, 0.0),
        goals=[(1.0, 0.0)], params_toml=bad,
    )  # fmt: skip
    mpc.session.put(KEYS.episode_start, encode(start))
    refused = answer(mpc, 1)
    assert refused.service == "mpc" and "limits.vx_max" in refused.error and "finite" in refused.error
    health = newest_health(mpc, lambda h: h.counts.get("episode_errors", 0) >= 1)
    assert health.counts["episode_errors"] == 1 and "vx_max" in health.last_error
    assert mpc.process.poll() is None
    mpc.session.put(KEYS.episode_start, episode_start(2, params))  # back to the built problem
    assert answer(mpc, 2).error == ""
    mpc.session.put(KEYS.episode_start, episode_start(3))  # same params again (none given)
    assert answer(mpc, 3).error == ""
    assert newest_health(mpc).counts["episode_errors"] == 1
    assert mpc.process.poll() is None


HANGING_CLOSE = """
import logging, sys, time
from shared.runtime.service import ServiceShell, parse_service_args, service_parser
logging.basicConfig(level=logging.INFO, stream=sys.stderr)
shell = ServiceShell("planner", parse_service_args(service_parser("planner", ""), sys.argv[1:]))
shell.on_close(lambda: time.sleep(3600))  # a last word that never returns, as a hung zenoh teardown
shell.run()
"""


def test_a_stop_whose_close_hangs_is_cut_off_with_every_stack_printed(
    endpoint: str, router: zenoh.Session, tmp_path: Path
) -> None:
    log = tmp_path / "hang.log"
    argv = [sys.executable, "-c", HANGING_CLOSE, "--namespace", "hangtest", "--connect", endpoint]
    with log.open("wb") as out:
        process = subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60.0
        while "up under" not in log.read_text() and time.monotonic() < deadline:
            assert process.poll() is None, log.read_text()
            time.sleep(0.1)
        process.terminate()
        stopped = time.monotonic()
        assert process.wait(CLOSE_LIMIT_S + 10.0) == 1
        assert time.monotonic() - stopped >= CLOSE_LIMIT_S - 0.5  # it was given its time to close
        assert "most recent call first" in log.read_text() and "<lambda>" in log.read_text()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_a_tick_only_loop_runs_first_on_its_inputs_in_lock_step_and_never_in_real_time(
    endpoint: str, router: zenoh.Session
) -> None:
    """A tick_only loop (the MPC's and the monitor's scan work) runs for a tick as soon as its own
    inputs are in, before the loop that needs more (the path, the command) and while that one
    still waits; on the wall clock it does not run at all."""
    keys = StackKeys("ticktest")
    options = parse_service_args(service_parser("mpc", ""), ["--namespace", keys.namespace, "--connect", endpoint])
    shell = ServiceShell("mpc", options)
    sender = peer(endpoint)
    ran: list[tuple[str, int]] = []
    try:
        shell.input("pose", keys.pose, Pose2D)
        shell.input("odom", keys.odom_raw, Pose2D)
        shell.add_loop(Loop("early", 2, 0.1, {"pose": 1}, lambda tick, _: ran.append(("early", tick)), tick_only=True))
        shell.add_loop(Loop("late", 2, 0.1, {"pose": 1, "odom": 2}, lambda tick, _: ran.append(("late", tick))))
        time.sleep(1.0)  # the subscribers reach the router
        sender.put(keys.episode_start, episode_start(7))

        def send(key: str, tick: int) -> None:
            header = Header(stamp=tick * 0.05, tick=tick, episode=7)
            sender.put(key, encode(Pose2D(header=header, x=0.0, y=0.0, psi=0.0)))

        def drain(until: Callable[[], bool]) -> None:
            deadline = time.monotonic() + 10.0
            while not until() and time.monotonic() < deadline:
                shell.process_one(0.05)

        drain(lambda: shell.episode == 7)
        send(keys.pose, 0)
        drain(lambda: len(ran) == 1)
        assert ran == [("early", 0)]  # the odometry is not in: only the loop that does not need it
        send(keys.odom_raw, 0)
        drain(lambda: len(ran) == 2)
        send(keys.pose, 1)
        send(keys.pose, 2)
        send(keys.odom_raw, 2)
        drain(lambda: len(ran) == 4)
        assert ran == [("early", 0), ("late", 0), ("early", 2), ("late", 2)]

        shell.lockstep = False  # real time: loops run on the wall clock, the tick_only one never
        for _ in range(3):
            shell._run_due_wall_loops()
            time.sleep(0.11)
        assert ran[4:] == [("late", -1)] * 3
    finally:
        shell.close()
        sender.close()
