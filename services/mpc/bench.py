"""Closed-loop MPC benchmark: every solver on the same fixed scenarios, side by side, in one process.

Each scenario is a path, a static LiDAR point set, optionally points that pop up mid-run, and
a start pose. The loop is the real one minus the network: solve, apply the first control for
one step dt with a finer kinematic integrator (no simulator), repeat. Solve times are the
controller's own ``solve_ms`` (the solver call); an episode's first tick is a cold start
(RTI starts with a full IPOPT solve there) and is reported apart from the per-tick figures.
``mean_tracking_diff_m`` compares each solver's closed-loop positions with IPOPT's at the same
ticks, so "ipopt" itself reads 0.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from services.mpc.nlp import MpcController
from shared.params import MpcParams, RobotLimits

FloatArray = NDArray[np.float64]
SolverName = Literal["ipopt", "rti"]
SUBSTEPS = 10  # integrator sub-steps per MPC step


@dataclass(frozen=True)
class Scenario:
    """A fixed closed-loop test case (world frame, metres)."""

    name: str
    path: FloatArray  # (K, 2)
    points: FloatArray  # (P, 2) static obstacle points
    ticks: int
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    popup_points: FloatArray = field(default_factory=lambda: np.empty((0, 2)))
    popup_tick: int = 0  # tick from which popup_points are visible


def _line(a: tuple[float, float], b: tuple[float, float], spacing: float) -> FloatArray:
    n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / spacing) + 1)
    return np.linspace(a, b, n)


def _disc(cx: float, cy: float, radius: float, n: int = 8) -> FloatArray:
    angles = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.stack((cx + radius * np.cos(angles), cy + radius * np.sin(angles)), axis=1)


def scenarios() -> list[Scenario]:
    """The four fixed scenarios: straight line, L-turn, cluttered corridor, pop-up obstacle."""
    corridor_walls = np.vstack((_line((-1.0, 1.5), (11.0, 1.5), 0.25), _line((-1.0, -1.5), (11.0, -1.5), 0.25)))
    pillars = np.vstack((_disc(3.0, 0.55, 0.15), _disc(5.5, -0.6, 0.15), _disc(8.0, 0.5, 0.15)))
    return [
        Scenario("straight", _line((0.0, 0.0), (8.0, 0.0), 0.2), np.empty((0, 2)), ticks=100),
        Scenario("L-turn", np.vstack((_line((0.0, 0.0), (4.0, 0.0), 0.2), _line((4.0, 0.2), (4.0, 4.0), 0.2))),
                 _disc(4.9, -0.6, 0.2), ticks=130),
        Scenario("corridor", _line((0.0, 0.0), (10.0, 0.0), 0.2), np.vstack((corridor_walls, pillars)), ticks=150),
        Scenario("pop-up", _line((0.0, 0.0), (10.0, 0.0), 0.2), np.empty((0, 2)), ticks=120,
                 popup_points=_disc(3.2, 0.1, 0.2), popup_tick=30),
    ]  # fmt: skip


def integrate(pose: FloatArray, u: FloatArray, dt: float) -> FloatArray:
    """Apply the body-frame command ``u`` for ``dt`` [s] (holonomic kinematics, ``SUBSTEPS`` Euler steps)."""
    x = pose.copy()
    h = dt / SUBSTEPS
    for _ in range(SUBSTEPS):
        c, s = math.cos(x[2]), math.sin(x[2])
        x += h * np.array((u[0] * c - u[1] * s, u[0] * s + u[1] * c, u[2]))
    return x


@dataclass
class _Run:
    positions: list[FloatArray] = field(default_factory=list)  # per scenario, (ticks, 2)
    times_ms: list[float] = field(default_factory=list)
    cold_ms: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    failures: int = 0
    fallbacks: int = 0
    min_clearance_m: float = math.inf


def _run_solver(solver: SolverName, cases: Sequence[Scenario], params: MpcParams, limits: RobotLimits) -> _Run:
    controller = MpcController(params.model_copy(update={"solver": solver}), limits)
    run = _Run()
    for case in cases:
        controller.reset()
        pose = np.array(case.start, dtype=np.float64)
        u = np.zeros(3)
        trace = []
        for tick in range(case.ticks):
            visible = case.points if tick < case.popup_tick else np.vstack((case.points, case.popup_points))
            solution = controller.solve(pose, case.path, visible, u)
            (run.cold_ms if tick == 0 else run.times_ms).append(solution.solve_ms)
            run.iterations.append(solution.iterations)
            run.failures += not solution.success
            run.fallbacks += solution.status.startswith("rti->")
            u = solution.controls[0] if solution.success else np.zeros(3)
            pose = integrate(pose, u, params.dt)
            trace.append(pose[:2].copy())
            if len(visible):
                run.min_clearance_m = min(run.min_clearance_m, float(np.min(np.hypot(*(visible - pose[:2]).T))))
        run.positions.append(np.array(trace))
    return run


def bench_mpc(
    solvers: Sequence[SolverName] = ("ipopt", "rti"),
    json_out: Path | None = None,
    params: MpcParams | None = None,
    limits: RobotLimits | None = None,
) -> dict[str, Any]:
    """Run every solver on every scenario, print a table, optionally write the JSON; return it.

    JSON: {"solvers": [{"name", "median_ms", "p90_ms", "p99_ms", "max_ms", "mean_iterations",
    "failures", "mean_tracking_diff_m", "cold_start_ms", "fallbacks", "min_clearance_m",
    "ticks"}], "scenarios": [...]}. Tracking differences are against "ipopt", which is always run.
    """
    unknown = set(solvers) - {"ipopt", "rti"}
    if not solvers or unknown:
        raise ValueError(f"solvers must be a non-empty subset of ('ipopt', 'rti'), got {tuple(solvers)!r}")
    params = params or MpcParams()
    limits = limits or RobotLimits()
    cases = scenarios()
    names = list(dict.fromkeys(["ipopt", *solvers]))
    runs = {name: _run_solver(cast(SolverName, name), cases, params, limits) for name in names}
    baseline = np.vstack(runs["ipopt"].positions)
    rows = []
    for name in dict.fromkeys(solvers):
        run = runs[name]
        times = np.array(run.times_ms)
        diff = np.linalg.norm(np.vstack(run.positions) - baseline, axis=1)
        rows.append({
            "name": name,
            "median_ms": float(np.median(times)),
            "p90_ms": float(np.percentile(times, 90)),
            "p99_ms": float(np.percentile(times, 99)),
            "max_ms": float(np.max(times)),
            "mean_iterations": float(np.mean(run.iterations)),
            "failures": run.failures,
            "mean_tracking_diff_m": float(np.mean(diff)),
            "cold_start_ms": float(np.mean(run.cold_ms)),
            "fallbacks": run.fallbacks,
            "min_clearance_m": run.min_clearance_m,
            "ticks": len(run.iterations),
        })  # fmt: skip
    result: dict[str, Any] = {"solvers": rows, "scenarios": [case.name for case in cases]}
    print(format_table(rows))
    if json_out is not None:
        Path(json_out).write_text(json.dumps(result, indent=2) + "\n")
    return result


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The benchmark rows as a fixed-width text table."""
    header = (
        f"{'solver':<7} {'median':>7} {'p90':>7} {'p99':>7} {'max':>7} {'iters':>6} {'fail':>5} "
        f"{'fallbk':>6} {'diff_m':>8} {'clear_m':>7} {'cold':>7}"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        lines.append(
            f"{r['name']:<7} {r['median_ms']:7.2f} {r['p90_ms']:7.2f} {r['p99_ms']:7.2f} {r['max_ms']:7.2f} "
            f"{r['mean_iterations']:6.2f} {r['failures']:5d} {r['fallbacks']:6d} {r['mean_tracking_diff_m']:8.4f} "
            f"{r['min_clearance_m']:7.2f} {r['cold_start_ms']:7.2f}"
        )
    lines.append("times in ms per tick (solver call); cold = first tick of an episode, not in the columns")
    return "\n".join(lines)
