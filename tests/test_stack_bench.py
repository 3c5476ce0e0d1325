"""navstack bench stack: the tick's critical path from message stamps, the stamps on the wire, and one real
run of the command (its JSON fields and its kept logs)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

from navstack.stack_bench import STAGES, EpisodeStamps, critical_path, process_cpu_s, stage_graph
from shared.params import load_params
from shared.schemas import Header, Pose2D, decode, encode


def _clock(started: float, odom: float, cloud: float = 0.0, scan_ms: float = 0.0) -> dict[str, float]:
    return {"started_s": started, "odom_sent_s": odom, "cloud_sent_s": cloud, "scan_ms": scan_ms}


def test_even_tick_walks_the_cloud_chain_and_the_stages_add_up() -> None:
    """Tick 0 (a cloud tick, a graph tick): the chain runs scan -> grid -> graph -> plan -> mpc ->
    tracker -> monitor; every gap is transport and the split adds up to the tick's length."""
    graph = stage_graph(load_params(None))
    s = EpisodeStamps()
    s.clocks[0] = _clock(started=10.000, odom=10.001, cloud=10.006, scan_ms=4.0)
    s.clocks[1] = _clock(started=10.050, odom=10.051)
    s.sent["pose"][0] = (10.0015, 0.3)  # 0.2 ms from odom_raw to the bridge's start
    s.sent["grid"][0] = (10.012, 5.0)  # starts at 10.007: 1 ms after the cloud
    s.sent["graph"][0] = (10.020, 7.5)  # starts 0.5 ms after the grid was sent
    s.sent["path"][0] = (10.022, 1.0)  # starts 1 ms after the graph
    s.sent["plan"][0] = (10.035, 12.0)  # starts 1 ms after the path
    s.sent["cmd_raw"][0] = (10.0365, 0.5)  # starts 1 ms after the plan
    s.sent["cmd_vel"][0] = (10.039, 2.0)  # starts 0.5 ms after cmd_raw
    (split,) = critical_path(s, graph)
    assert split["total"] == pytest.approx(50.0)
    assert split["scan"] == pytest.approx(4.0)
    assert split["sim_step"] == pytest.approx(2.0)  # 6 ms from the tick's start to the cloud, less the scan
    assert split["grid"] == pytest.approx(5.0) and split["graph"] == pytest.approx(7.5)
    assert split["plan"] == pytest.approx(1.0) and split["mpc"] == pytest.approx(12.0)
    assert split["tracker"] == pytest.approx(0.5) and split["monitor"] == pytest.approx(2.0)
    assert split["odom"] == 0.0  # the pose came early: not on the chain
    assert split["transport"] == pytest.approx(1 + 0.5 + 1 + 1 + 1 + 0.5 + 11.0)  # the last: cmd_vel to the sim
    assert sum(split[stage] for stage in STAGES) == pytest.approx(split["total"])


def test_odd_tick_runs_through_the_pose_and_the_previous_plan() -> None:
    graph = stage_graph(load_params(None))
    s = EpisodeStamps()
    s.clocks[0] = _clock(started=10.000, odom=10.001, cloud=10.006, scan_ms=4.0)
    s.clocks[1] = _clock(started=10.050, odom=10.052)
    s.clocks[2] = _clock(started=10.060, odom=10.061)
    s.sent["plan"][0] = (10.035, 12.0)
    s.sent["pose"][1] = (10.0525, 0.4)
    s.sent["cmd_raw"][1] = (10.054, 0.5)
    s.sent["cmd_vel"][1] = (10.058, 3.0)
    (split,) = critical_path(s, graph)  # tick 0 has no cmd_vel: left out
    assert split["total"] == pytest.approx(10.0)
    assert split["sim_step"] == pytest.approx(2.0) and split["scan"] == 0.0
    assert split["odom"] == pytest.approx(0.4) and split["tracker"] == pytest.approx(0.5)
    assert split["monitor"] == pytest.approx(3.0) and split["mpc"] == 0.0
    assert sum(split[stage] for stage in STAGES) == pytest.approx(split["total"])


def test_a_tick_with_a_missing_stamp_is_left_out() -> None:
    graph = stage_graph(load_params(None))
    s = EpisodeStamps()
    s.clocks[1] = _clock(started=10.050, odom=10.052)
    s.clocks[2] = _clock(started=10.060, odom=10.061)
    s.sent["cmd_raw"][1] = (10.054, 0.5)  # no pose of tick 1, no plan of tick 0
    s.sent["cmd_vel"][1] = (10.058, 3.0)
    assert critical_path(s, graph) == []


def test_stamps_ride_on_the_wire_only() -> None:
    """encode(sent=...) stamps the header on the wire; the object keeps its own, and old payloads
    without the stamps still decode (backward compatible)."""
    pose = Pose2D(header=Header(stamp=1.5, tick=3, episode=2), x=1.0, y=2.0, psi=0.1)
    wire = encode(pose, (123.25, 4.5))
    back = decode(wire, Pose2D)
    assert (back.header.sent_s, back.header.work_ms) == (123.25, 4.5)
    assert pose.header.sent_s == 0.0 and back.model_copy(update={"header": pose.header}) == pose
    old = msgpack.unpackb(encode(pose))
    del old["header"]["sent_s"], old["header"]["work_ms"]
    assert decode(msgpack.packb(old), Pose2D) == pose


def test_process_cpu_of_this_process() -> None:
    import os

    first = process_cpu_s(os.getpid())
    assert first is not None and math.isfinite(first) and first > 0.0
    sum(i * i for i in range(2_000_000))
    second = process_cpu_s(os.getpid())
    assert second is not None and second >= first
    assert process_cpu_s(2**22 + 12345) is None  # no such process


def test_bench_stack_runs_the_real_stack_and_keeps_its_logs(tmp_path: Path) -> None:
    """The smoke suite through the real processes: the JSON fields users read (issue 17), every
    service's CPU, the digests of the episode, and the services' logs kept under --log-dir."""
    out = tmp_path / "bench.json"
    argv = [sys.executable, "-m", "navstack.cli", "bench", "stack", "--world", "E2", "--suite", "smoke"]
    argv += ["--solver", "rti", "--json", str(out), "--log-dir", str(tmp_path / "logs")]
    run = subprocess.run(argv, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-2000:]
    figures = json.loads(out.read_text())
    assert figures["solver"] == "rti" and figures["tasks"] == 1
    assert figures["rtf"] > 0 and figures["sim_s_per_cpu_s"] > 0
    services = {"sim", "odom_bridge", "mapper", "planner", "mpc", "tracker", "monitor", "router"}
    assert services <= set(figures["cpu_ms_per_sim_s"])
    assert set(figures["tick_ms"]) == {*STAGES, "total"}
    assert all({"median", "p90"} <= set(stage) for stage in figures["tick_ms"].values())
    (episode,) = figures["episodes"]
    assert episode["success"] and not episode["stack_failure"]
    assert len(episode["trajectory_digest"]) == 64 and len(episode["command_digest"]) == 64
    logs = Path(figures["logs"])
    assert logs.parent == tmp_path / "logs" / "bench"
    assert {f"{name}.log" for name in services} <= {p.name for p in logs.iterdir()}
    assert f"logs in {logs}" in run.stderr
