"""`navstack run` / `up` start-up and bad input: one line and exit 2, a port of its own, a log folder per run.

The back-to-back test starts ``navstack run`` NAVSTACK_STARTS times (default 2; the issue's figure
is 30: ``NAVSTACK_STARTS=30 python3 -m pytest -q tests/test_startup.py -k back_to_back``) while
two CPU burners load both cores, and every start must end in a successful mission.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from navstack.cli import build_parser, join_negative_values
from tests.conftest import REPO

SHORT_TASK = ["--world", "E2", "--start", "-7.2,0", "--goal", "-6.0,0.3"]  # 1.2 m in the west room


def navstack(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "navstack.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s
    )


def one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def test_negative_numbers_are_values_of_start_and_goal() -> None:
    argv = join_negative_values(["run", "--world", "E2", "--start", "-2.25,3,1.57", "--goal", "-1,-.5"])
    args = build_parser().parse_args(argv)
    assert args.start == (-2.25, 3.0, 1.57) and args.goal == [(-1.0, -0.5)]
    assert join_negative_values(["run", "--start=-1,2", "--seed", "3"]) == ["run", "--start=-1,2", "--seed", "3"]


def test_a_goal_outside_the_world_exits_2_with_one_line(tmp_path: Path) -> None:
    proc = navstack("run", "--world", "E1", "--start", "-2.25,3,1.57", "--goal", "500,500", "--log-dir", str(tmp_path))
    assert proc.returncode == 2
    assert "goal 500.0,500.0 is outside world E1" in one_line(proc.stderr)
    assert not list(tmp_path.iterdir())  # nothing was started


def test_an_unknown_plant_exits_2_with_one_line(tmp_path: Path) -> None:
    proc = navstack("run", "--world", "E2", "--plant", "windy", "--log-dir", str(tmp_path))
    assert proc.returncode == 2
    assert "--plant: invalid choice: 'windy'" in one_line(proc.stderr)
    assert not list(tmp_path.iterdir())  # nothing was started


def test_a_world_without_tasks_exits_2_with_one_line(tmp_path: Path) -> None:
    world = tmp_path / "empty.toml"
    world.write_text(
        '[world]\nname = "empty"\nbounds = [-5.0, -5.0, 5.0, 5.0]\n\n'
        '[[box]]\nname = "b"\ncenter = [1.0, 1.0]\nsize = [0.5, 0.5, 1.0]\n'
    )
    proc = navstack("run", "--world", str(world), "--log-dir", str(tmp_path / "logs"))
    assert proc.returncode == 2
    assert "no tasks in suite 'all'" in one_line(proc.stderr)


@pytest.fixture
def busy_endpoint() -> Iterator[str]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def test_a_busy_endpoint_makes_run_and_up_exit_2_with_one_line(busy_endpoint: str, tmp_path: Path) -> None:
    for command in (["run", "--world", "E2", "--suite", "smoke"], ["up", "--profile", "sim", "--duration", "5"]):
        proc = navstack(*command, "--zenoh-listen", busy_endpoint, "--log-dir", str(tmp_path), timeout_s=60.0)
        assert proc.returncode == 2, proc.stderr
        assert f"{busy_endpoint} is busy" in one_line(proc.stderr)
    assert not list(tmp_path.iterdir())


@pytest.mark.integration
def test_two_runs_side_by_side_each_pick_a_port_and_a_log_folder(tmp_path: Path) -> None:
    argv = [sys.executable, "-m", "navstack.cli", "run", *SHORT_TASK, "--log-dir", str(tmp_path)]
    runs = [subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in "ab"]
    outputs = [run.communicate(timeout=300) for run in runs]
    for run, (stdout, stderr) in zip(runs, outputs, strict=True):
        assert run.returncode == 0, stderr
        assert "success 100% of 1" in stdout
    routers = {line.split("router on ")[1].split(",")[0] for _, err in outputs for line in err.splitlines()
               if "router on " in line}  # fmt: skip
    assert len(routers) == 2
    folders = sorted(p for p in (tmp_path / "nav").iterdir())
    assert len(folders) == 2 and all((p / "sim.log").is_file() and (p / "router.log").is_file() for p in folders)


def burner() -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


@pytest.mark.integration
def test_back_to_back_runs_under_two_cpu_burners_all_succeed(tmp_path: Path) -> None:
    starts = int(os.environ.get("NAVSTACK_STARTS", "2"))
    burners = [burner(), burner()]
    walls: list[float] = []
    try:
        for index in range(starts):
            started = time.monotonic()
            proc = navstack("run", *SHORT_TASK, "--log-dir", str(tmp_path), timeout_s=300.0)
            walls.append(time.monotonic() - started)
            assert proc.returncode == 0, f"start {index + 1} of {starts}: {proc.stderr[-2000:]}"
            assert "success 100% of 1" in proc.stdout, proc.stdout
    finally:
        for process in burners:
            process.send_signal(signal.SIGKILL)
            process.wait()
    print(f"\n{starts} starts under two burners: wall {min(walls):.1f}-{max(walls):.1f} s, all succeeded")
