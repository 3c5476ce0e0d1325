"""``navstack bench grid``: the occupancy grid's cost per scan, its variants side by side.

The same scans (the sim's LiDAR on a world's first task, the robot driving a scripted arc, a scan
every 0.1 s: ``services.sim.bench.scripted_scans``, which ``navstack bench grid`` passes in) go
through three mappings: ``scan_only`` (each scan alone, returns joined by
distance only: the grid as the paper builds it, plus our thin-wall fix), ``bearing_bridging``
(far grazing returns joined by bearing too) and ``default`` (also the remembered returns of the
last ``memory_s``). Figures are wall-clock milliseconds per scan, filter included, with each
variant's ratio to ``scan_only``; the machine's load moves them, so compare within one run.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from services.mapper.grid import RecentReturns, build_grid
from shared.grid import filter_cloud
from shared.params import GridParams

Scan = tuple[float, tuple[float, float], np.ndarray]


def _variants() -> dict[str, GridParams]:
    default = GridParams()
    return {
        "scan_only": default.model_copy(update={"bridge_max_m": 0.0, "memory_s": 0.0}),
        "bearing_bridging": default.model_copy(update={"memory_s": 0.0}),
        "default": default,
    }


def bench_grid(world: str, scans: Sequence[Scan]) -> dict[str, Any]:
    """Median and p90 [ms] of filter + memory + grid per scan for each variant, and ratios.

    ``scans``: (stamp [s], robot xy [m], world-frame cloud (N, 3)) in time order, as
    ``services.sim.bench.scripted_scans`` records them on ``world``.
    """
    figures: dict[str, Any] = {"world": world, "scans": len(scans), "variants": {}}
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
