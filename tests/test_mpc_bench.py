"""MPC benchmark: runs the fixed scenarios and writes the documented JSON (no timing assertions)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.mpc.bench import bench_mpc, integrate

KEYS = {"name", "median_ms", "p90_ms", "p99_ms", "max_ms", "mean_iterations", "failures", "mean_tracking_diff_m"}


def test_bench_writes_the_documented_json(tmp_path: Path) -> None:
    out = tmp_path / "mpc.json"
    result = bench_mpc(solvers=("ipopt",), json_out=out)
    assert json.loads(out.read_text()) == result
    (row,) = result["solvers"]
    assert set(row) >= KEYS and row["name"] == "ipopt"
    assert row["failures"] == 0 and row["mean_tracking_diff_m"] == 0.0
    assert row["min_clearance_m"] > 0.0  # no contact with any obstacle point
    assert result["scenarios"] == ["straight", "L-turn", "corridor", "pop-up"]


def test_integrator_matches_the_exact_arc() -> None:
    # Constant (v, 0, omega) traces a circle of radius v/omega; 10 Euler sub-steps are close to it.
    pose = integrate(np.zeros(3), np.array([1.0, 0.0, 1.0]), 0.1)
    np.testing.assert_allclose(pose, [np.sin(0.1), 1 - np.cos(0.1), 0.1], atol=5e-4)


def test_unknown_solver_is_rejected() -> None:
    with pytest.raises(ValueError, match="solvers"):
        bench_mpc(solvers=("fatrop",))  # type: ignore[arg-type]
