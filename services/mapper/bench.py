"""``navstack bench grid``: the occupancy grid's cost per scan, its variants side by side.

The same scans (the sim's LiDAR on a world's first task, the robot driving a scripted arc, a scan
every 0.1 s) go through three mappings: ``scan_only`` (each scan alone, returns joined by
distance only: the grid as the paper builds it, plus our thin-wall fix), ``bearing_bridging``
(far grazing returns joined by bearing too) and ``default`` (also the remembered returns of the
last ``memory_s``). Figures are wall-clock milliseconds per scan, filter included, with each
variant's ratio to ``scan_only``; the machine's load moves them, so compare within one run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from services.mapper.grid import RecentReturns, build_grid
from shared.grid import filter_cloud
from shared.params import GridParams


def _variants() -> dict[str, GridParams]:
    default = GridParams()
    return {
        "scan_only": default.model_copy(update={"bridge_max_m": 0.0, "memory_s": 0.0}),
        "bearing_bridging": default.model_copy(update={"memory_s": 0.0}),
        "default": default,
    }


def bench_grid(world: str | Path = "E2", seconds: float = 10.0, seed: int = 0) -> dict[str, Any]:
    """Median and p90 [ms] of filter + memory + grid per scan for each variant, and ratios."""
    from services.sim.physics import Simulator
    from shared.worlds import load_world

    w = load_world(world)
    task = w.tasks[0] if w.tasks else w.adhoc_task((0.0, 0.0, 0.0), [(1.0, 0.0)])
    scans: list[tuple[float, tuple[float, float], np.ndarray]] = []
    with Simulator(w, seed=seed) as sim:
        sim.reset(task)
        dt = 0.1
        for k in range(int(round(seconds / dt))):
            if sim.step((0.4, 0.0, 0.25), dt):
                sim.reset(task)
            scans.append((k * dt, (sim.state.x, sim.state.y), sim.scan()))
    figures: dict[str, Any] = {"world": w.name, "scans": len(scans), "variants": {}}
    for name, params in _variants().items():
        memory = RecentReturns.from_params(params)
        times, returns = [], []
        for stamp, robot, points in scans:
            t0 = time.perf_counter()
            kept = memory.update(stamp, filter_cloud(points, robot, params), robot)
            build_grid(kept, robot, params)
            times.append((time.perf_counter() - t0) * 1e3)
            returns.append(len(kept))
        figures["variants"][name] = {
            "median_ms": float(np.median(times)),
            "p90_ms": float(np.percentile(times, 90)),
            "thinned_returns_mean": float(np.mean(returns)),
        }
    base = figures["variants"]["scan_only"]["median_ms"]
    for cell in figures["variants"].values():
        cell["ratio_to_scan_only"] = cell["median_ms"] / base if base > 0 else None
    return figures
