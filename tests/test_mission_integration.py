"""Missions through the real service processes: `navstack run`, lock-step determinism, a stalled stack."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from deploy.stack import AliveWatcher, launch_variables, make_supervisor
from navstack.mission import params_toml, request_episode
from shared.digest import series_digest
from shared.params import StackParams
from shared.schemas import EpisodeRequest, Health, StackKeys, decode
from shared.schemas.keys import SERVICES
from tests.conftest import REPO, peer

pytestmark = pytest.mark.integration


def test_navstack_run_smoke_writes_json_pictures_and_mcap(endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "navstack.cli",
            "run",
            "--world",
            "E2",
            "--suite",
            "smoke",
            "--zenoh-listen",
            endpoint,
            "--json",
            str(out / "r.json"),
            "--png",
            str(out / "png"),
            "--record",
            str(out / "run.mcap"),
            "--log-dir",
            str(tmp_path / "logs"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((out / "r.json").read_text())
    (task,) = report["tasks"]
    assert set(task) >= {
        "world",
        "task",
        "success",
        "collision",
        "time_to_goal_s",
        "path_length_m",
        "mpc_solve_ms_mean",
        "mpc_solve_ms_p95",
        "score",
        "trajectory_digest",
        "command_digest",
    }
    assert all(len(task[k]) == 64 for k in ("trajectory_digest", "command_digest"))
    assert task["success"] and not task["collision"] and task["score"] > 0.35
    assert report["summary"]["success_rate"] == 1.0
    assert list((out / "png").glob("*.png"))
    with open(out / "run.mcap", "rb") as stream:
        topics = {channel.topic for _, channel, _ in make_reader(stream).iter_messages()}
    assert {"nav/sensors/cloud", "nav/control/cmd_vel", "nav/map/grid", "nav/control/plan"} <= topics


@pytest.fixture
def stack(endpoint: str, tmp_path: Path) -> Iterator[tuple[zenoh.Session, StackKeys, dict[str, Health]]]:
    keys = StackKeys("mtest")
    supervisor = make_supervisor("sim", launch_variables(keys.namespace, endpoint, None, False), tmp_path)
    supervisor.start()
    session = peer(endpoint)
    health: dict[str, Health] = {}
    session.declare_subscriber(
        keys.health_all,
        lambda s: health.__setitem__(str(s.key_expr).rsplit("/", 1)[1], decode(s.payload.to_bytes(), Health)),
    )
    try:
        assert AliveWatcher(session, keys).wait_for(SERVICES, 60.0, supervisor) == set()
        time.sleep(0.5)  # the sim's queryable reaches this session's routing table
        yield session, keys, health
    finally:
        session.close()
        supervisor.stop()


def test_two_lockstep_episodes_of_a_task_are_identical(stack: tuple[zenoh.Session, StackKeys, dict]) -> None:
    session, keys, _ = stack
    request = EpisodeRequest(
        world="E1", task="e1_smoke", seed=3, params_toml=params_toml(StackParams()), record_trace=True
    )
    first = request_episode(session, keys, request, 120.0)
    second = request_episode(session, keys, request, 120.0)
    assert first.success and not first.stack_failure and first.trajectory
    assert first.trajectory == second.trajectory
    assert first.commands == second.commands
    assert first.trajectory_digest == second.trajectory_digest == series_digest(first.trajectory)
    assert first.command_digest == second.command_digest == series_digest(first.commands)
    assert first.episode != second.episode


def test_a_stalled_stack_fails_the_episode_within_its_timeout(stack: tuple[zenoh.Session, StackKeys, dict]) -> None:
    session, keys, health = stack
    deadline = time.monotonic() + 10.0
    while "tracker" not in health and time.monotonic() < deadline:
        time.sleep(0.1)
    tracker = health["tracker"].pid
    os.kill(tracker, signal.SIGSTOP)  # frozen, not dead: no cmd_vel, token still held
    try:
        started = time.monotonic()
        result = request_episode(
            session, keys, EpisodeRequest(world="E2", task="e2_smoke", params_toml=params_toml(StackParams())), 60.0
        )
        waited = time.monotonic() - started
    finally:
        os.kill(tracker, signal.SIGCONT)
    assert not result.success
    assert "no cmd_vel" in result.stack_failure or "no Ready" in result.stack_failure
    assert waited < 30.0  # the stall timeout (5 s) or the Ready timeout (20 s), never a hang
