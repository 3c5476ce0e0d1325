"""The sim process's episode result on a clutter world: clearance, clutter metric and the recoveries
it counts, and the ground-truth route length it reports on a clutter and a shipped world. The
test drives a real sim process over Zenoh as a scripted stack would: Ready for every service, a
plan every MPC tick, a straight command every tick, and RecoveryEvents along the way."""

from __future__ import annotations

import queue
import subprocess
import sys
import threading

import pytest
import zenoh

from deploy.stack import wait_for_queryable
from navstack.mission import params_toml, request_episode
from services.sim.api import ground_truth_route
from shared.params import StackParams
from shared.schemas import (
    Clock,
    EpisodeRequest,
    EpisodeStart,
    Header,
    MpcPlan,
    Ready,
    RecoveryEvent,
    StackKeys,
    VelocityCommand,
    decode,
    encode,
)
from shared.schemas.keys import STACK_SERVICES
from shared.worlds import load_world
from tests.conftest import REPO, peer

RECOVERY_TICKS = (10, 20, 30)


class ScriptedStack:
    """Answers the sim like a stack that drives straight ahead at 1 m/s and reports recoveries."""

    def __init__(self, session: zenoh.Session, keys: StackKeys) -> None:
        self.session, self.keys = session, keys
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self.stop = threading.Event()
        self.episode = 0
        self._subs = [
            session.declare_subscriber(key, lambda s, k=key: self.inbox.put((k, s.payload.to_bytes())))
            for key in (keys.episode_start, keys.clock)
        ]
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        keys = self.keys
        while not self.stop.is_set():
            try:
                key, payload = self.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if key == keys.episode_start:
                self.episode = decode(payload, EpisodeStart).episode
                for service in STACK_SERVICES:
                    self.session.put(keys.ready(service), encode(Ready(service=service, episode=self.episode)))
                continue
            clock = decode(payload, Clock)
            header = Header(stamp=clock.t, tick=clock.tick, episode=clock.episode)
            if clock.tick in RECOVERY_TICKS:
                self.session.put(keys.recovery, encode(RecoveryEvent(header=header, behaviour="back_up")))
            if clock.tick == 15:  # another episode's event and a malformed one are not counted
                other = header.model_copy(update={"episode": clock.episode + 5})
                self.session.put(keys.recovery, encode(RecoveryEvent(header=other, behaviour="turn")))
                self.session.put(keys.recovery, b"\x00not msgpack")
            if clock.tick % 2 == 0:
                plan = MpcPlan(
                    header=header,
                    dt=0.1,
                    states=[],
                    controls=[],
                    solve_ms=1.0,
                    iterations=1,
                    status="ok",
                    cost=0.0,
                    success=True,
                )
                self.session.put(keys.plan, encode(plan))
            self.session.put(keys.cmd_vel, encode(VelocityCommand(header=header, vx=1.0, vy=0.0, omega=0.0)))


@pytest.mark.usefixtures("router")
def test_clutter_episode_reports_clearance_metric_and_the_episodes_recoveries(endpoint: str) -> None:
    sim = subprocess.Popen(
        [sys.executable, "-m", "services.sim", "--connect", endpoint, "--lockstep", "--world=clutter-0"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    session = peer(endpoint)
    keys = StackKeys()
    stack = ScriptedStack(session, keys)
    try:
        assert wait_for_queryable(session, keys.episode_run, 90.0), "the sim's episode queryable never appeared"
        request = EpisodeRequest(world="clutter-0", task="cross", params_toml=params_toml(StackParams()))
        result = request_episode(session, keys, request, 240.0)
        # a shipped world has no proven route: the sim reports its own ground-truth route
        request = EpisodeRequest(world="E1", task="e1_straight", params_toml=params_toml(StackParams()))
        shipped = request_episode(session, keys, request, 240.0)
    finally:
        stack.stop.set()
        session.close()
        sim.terminate()
        _, err = sim.communicate(timeout=20)
    assert result.success and not result.collision, (result.stack_failure, err[-2000:])
    assert result.recoveries == len(RECOVERY_TICKS)
    # seed 0 is an open field whose proven route is the straight line (10 m): T_opt = 10 s at 1 m/s,
    # reached in about 11 s, under 2 T_opt: the metric's best, 0.5
    assert result.clutter_metric == pytest.approx(0.5)
    assert result.time_to_goal_s is not None and result.time_to_goal_s < 20.0
    # the straight line passes its posts with the proof's room or more, and nothing touches
    assert result.min_clearance_m is not None and 0.05 < result.min_clearance_m < 1.0
    # the tuner's route time reference: the proven route's length here, the footprint route on E1
    assert result.route_m == load_world("clutter-0").task("cross").reference_route_m == pytest.approx(10.0)
    world = load_world("E1")
    route = ground_truth_route(world, world.task("e1_straight"))
    assert route is not None and shipped.route_m == pytest.approx(route.length) and shipped.route_m >= 10.0
