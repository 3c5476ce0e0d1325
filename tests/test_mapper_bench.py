"""Grid benchmark: three variants on the same scans, the documented figures (no timing assertions)."""

from __future__ import annotations

import subprocess
import sys

from services.mapper.bench import bench_grid
from services.sim.bench import scripted_scans
from shared.worlds import load_world


def test_bench_grid_reports_each_variant_against_scan_only() -> None:
    figures = bench_grid("E2", scripted_scans(load_world("E2"), seconds=0.5))
    assert figures["world"] == "E2" and figures["scans"] == 5
    variants = figures["variants"]
    assert list(variants) == ["scan_only", "bearing_bridging", "default"]
    for cell in variants.values():
        assert set(cell) == {"median_ms", "p90_ms", "thinned_returns_mean", "ratio_to_scan_only"}
        assert cell["median_ms"] > 0.0
    assert variants["scan_only"]["ratio_to_scan_only"] == 1.0
    # The memory adds the returns of earlier scans; bridging adds none of its own.
    assert variants["default"]["thinned_returns_mean"] > variants["scan_only"]["thinned_returns_mean"]
    assert variants["bearing_bridging"]["thinned_returns_mean"] == variants["scan_only"]["thinned_returns_mean"]


def test_bench_grid_refuses_an_unknown_world_in_one_line() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "navstack.cli", "bench", "grid", "--world", "no_such_world"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2
    last = run.stderr.strip().splitlines()[-1]  # pybullet prints its build banner on import
    assert last.startswith("navstack bench: no_such_world:")
