"""A lock-step episode is a pure function of (world, task, seed, params, code): try to break it.

The same smoke episode through `navstack run` alone; with the recorder on, beside two busy CPU
burners; with the whole stack at nice 10 and a caller's environment that asks for other BLAS
kernels, threads and numpy loops; and through `navstack eval` with 1 and with 2 farm workers.
Every run must give the same trajectory and command digests.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port

pytestmark = pytest.mark.integration

BASELINE = REPO / "params" / "baseline.toml"
WORLD, TASK = "E2", "e2_smoke"
# A caller's environment that makes an unpinned stack compute like another CPU: other BLAS kernels
# and threads, and numpy's loops of the x86-64-v2 baseline only.
OTHER_MACHINE = {
    "OPENBLAS_CORETYPE": "Prescott",
    "OPENBLAS_NUM_THREADS": "2",
    "OMP_NUM_THREADS": "2",
    "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
}


@contextmanager
def cpu_burners(count: int = 2) -> Iterator[None]:
    """``count`` processes spinning on the CPU for as long as the block runs."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()


def navstack(argv: list[str], prefix: list[str] | None = None, env: dict[str, str] | None = None) -> None:
    proc = subprocess.run(
        [*(prefix or []), sys.executable, "-m", "navstack.cli", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]


def run_digests(tmp_path: Path, name: str, record: bool = False, **kwargs: object) -> tuple[str, str]:
    out = tmp_path / name
    argv = ["run", "--world", WORLD, "--suite", "smoke", "--params", str(BASELINE), "--json", str(out / "r.json")]
    argv += ["--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--log-dir", str(out / "logs")]
    if record:
        argv += ["--record", str(out / "run.mcap")]
    navstack(argv, **kwargs)  # type: ignore[arg-type]
    (task,) = json.loads((out / "r.json").read_text())["tasks"]
    assert task["task"] == TASK and task["success"]
    return task["trajectory_digest"], task["command_digest"]


def eval_digests(tmp_path: Path, workers: int) -> tuple[str, str]:
    """The digests of the smoke episode run twice (two params sets, the same file) on ``workers`` slots."""
    out = tmp_path / f"eval{workers}"
    argv = ["eval", "--params", f"baseline={BASELINE}", "--params", f"again={BASELINE}", "--worlds", WORLD]
    argv += ["--suite", "smoke", "--workers", str(workers), "--out", str(out), "--log-dir", str(out / "logs")]
    navstack(argv)
    episodes = json.loads((out / "results.json").read_text())["episodes"]
    assert len(episodes) == 2 and all(e["ran"] and e["task"] == TASK for e in episodes)
    first, second = ((e["trajectory_digest"], e["command_digest"]) for e in episodes)
    assert first == second
    return first


@pytest.fixture(scope="module")
def alone(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    """The digests of the smoke episode run alone, the reference of every test here."""
    return run_digests(tmp_path_factory.mktemp("alone"), "alone")


def test_beside_two_cpu_burners_with_the_recorder_on(alone: tuple[str, str], tmp_path: Path) -> None:
    with cpu_burners():
        assert run_digests(tmp_path, "loaded", record=True) == alone


def test_at_another_nice_level_with_another_machines_environment(alone: tuple[str, str], tmp_path: Path) -> None:
    assert run_digests(tmp_path, "niced", prefix=["nice", "-n", "10"], env=OTHER_MACHINE) == alone


@pytest.mark.parametrize("workers", [1, 2])
def test_through_the_farm(alone: tuple[str, str], tmp_path: Path, workers: int) -> None:
    assert eval_digests(tmp_path, workers) == alone


def test_an_rti_episode_repeats_to_the_last_bit_after_others_in_the_same_stack(tmp_path: Path) -> None:
    """The smoke episode three times in one stack with the RTI solver: each is the first one's to
    the last bit. With the solver memory of an earlier episode reused, the third one's path length
    differed in the 15th digit (3.010463888757876 vs ...8834 m), and longer episodes in the digests."""
    world = tmp_path / "E2_thrice.toml"
    text = (REPO / "shared" / "worlds" / "E2.toml").read_text()
    world.write_text(text[: text.index("[suites]")] + '[suites]\nthrice = ["e2_smoke", "e2_smoke", "e2_smoke"]\n')
    out = tmp_path / "r.json"
    argv = ["run", "--world", str(world), "--suite", "thrice", "--params", str(REPO / "params" / "baseline_rti.toml")]
    navstack(argv + ["--json", str(out), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--log-dir", str(tmp_path)])
    tasks = json.loads(out.read_text())["tasks"]
    assert len(tasks) == 3 and all(task["success"] for task in tasks)
    fields = ("trajectory_digest", "command_digest", "path_length_m", "time_to_goal_s")
    first = {name: tasks[0][name] for name in fields}
    assert all({name: task[name] for name in fields} == first for task in tasks[1:])
