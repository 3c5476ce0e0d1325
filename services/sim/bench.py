"""``navstack bench sim`` and the scans of ``navstack bench grid``: the sim's LiDAR and stepping
on a world's first task, the robot driving a scripted arc (no stack)."""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p

from services.sim.lidar import Lidar, LidarConfig, add_merged_mesh, primitive_body
from services.sim.physics import RobotConfig, Simulator
from services.sim.raycast import PybulletRays
from shared.worlds import World, load_world


def _percentile_ms(samples: list[float], q: float) -> float:
    return round(float(np.percentile(np.asarray(samples) * 1e3, q)), 3)


def scripted_scans(
    world: World, seconds: float = 10.0, seed: int = 0
) -> list[tuple[float, tuple[float, float], np.ndarray]]:
    """The scans of ``navstack bench grid``: (stamp [s], robot xy [m], world-frame cloud (N, 3)).

    The robot starts at the world's first task (an ad-hoc task at the origin without one) and
    drives a slow arc, reset on collision, with a LiDAR scan every 0.1 s for ``seconds``.
    """
    task = world.tasks[0] if world.tasks else world.adhoc_task((0.0, 0.0, 0.0), [(1.0, 0.0)])
    scans: list[tuple[float, tuple[float, float], np.ndarray]] = []
    with Simulator(world, seed=seed) as sim:
        sim.reset(task)
        dt = 0.1
        for k in range(int(round(seconds / dt))):
            if sim.step((0.4, 0.0, 0.25), dt):
                sim.reset(task)
            scans.append((k * dt, (sim.state.x, sim.state.y), sim.scan()))
    return scans


def bench_sim(world: str | Path = "E2", seconds: float = 10.0, seed: int = 0, dt: float = 0.02) -> dict[str, Any]:
    """Time LiDAR scans and sim stepping on a world's first task (no stack, a scripted command).

    The robot drives a slow arc (reset on collision) for ``seconds`` of sim time at ``dt`` with a
    scan every 0.1 s (10 Hz), once per ray engine (``embree``, the default, and ``pybullet``), the
    two runs interleaved scan by scan so that the machine's load falls on both alike:
    ``real_time_factor`` is sim time over wall time of the default engine's loop. Each scan's
    noise-free ranges of the two engines are compared (``engines_max_range_diff_m``, and how many
    rays differ at all). The same pattern is then cast from the start pose with pybullet against
    the merged mesh and against the solids as separate primitive bodies (a client of their own, no
    mask), with 0 (all cores) and 1 threads.
    """
    w = load_world(world)
    task = w.tasks[0] if w.tasks else w.adhoc_task((0.0, 0.0, 0.0), [(1.0, 0.0)])
    lidar = LidarConfig()
    engines = ("embree", "pybullet")
    sims = {name: Simulator(w, RobotConfig(), lidar.model_copy(update={"engine": name}), seed=seed) for name in engines}
    try:
        for sim in sims.values():
            sim.reset(task)
        scan_times: dict[str, list[float]] = {name: [] for name in engines}
        step_times: list[float] = []
        points: list[int] = []
        differing = rays = 0
        max_diff = 0.0
        steps = int(round(seconds / dt))
        per_scan = max(1, int(round(0.1 / dt)))
        wall = 0.0
        for k in range(steps):
            for name, sim in sims.items():
                t0 = time.perf_counter()
                if sim.step((0.4, 0.0, 0.25), dt):
                    sim.reset(task)
                took = time.perf_counter() - t0
                if name == engines[0]:
                    step_times.append(took)
                    wall += took
            if k % per_scan == 0:
                for name, sim in sims.items():
                    t0 = time.perf_counter()
                    cloud = sim.scan()
                    took = time.perf_counter() - t0
                    scan_times[name].append(took)
                    if name == engines[0]:
                        points.append(len(cloud))
                        wall += took
                # noise-free ranges of both engines from the same pose and pattern
                lidars = [sims[name]._lidar for name in engines]
                origin, rotation = lidars[0].sensor_pose(
                    sims[engines[0]].state.x, sims[engines[0]].state.y, sims[engines[0]].state.yaw
                )
                ranges = []
                for caster in lidars:
                    repetitive = caster.config.model_copy(update={"nonrepetitive": False})
                    ranges.append(
                        Lidar(repetitive, caster.engine, np.random.default_rng(0)).ranges(origin, rotation)[0]
                    )
                a, b = ranges
                rays += len(a)
                differing += int(np.count_nonzero(a != b))
                both = np.isfinite(a) & np.isfinite(b)
                if np.any(np.isfinite(a) != np.isfinite(b)):
                    max_diff = math.inf
                elif both.any():
                    max_diff = max(max_diff, float(np.max(np.abs(a[both] - b[both]))))
        clearance_times = []
        sim = sims[engines[0]]
        for _ in range(50):
            t0 = time.perf_counter()
            sim.clearance()
            clearance_times.append(time.perf_counter() - t0)
        triangles = sim.mesh_triangles
    finally:
        for sim in sims.values():
            sim.close()
    variants: dict[str, dict[str, float]] = {}
    for scene in ("merged_mesh", "separate_bodies"):
        client = p.connect(p.DIRECT)
        try:
            if scene == "merged_mesh":
                add_merged_mesh(client, w.solids())
            else:
                for solid in w.solids():
                    primitive_body(client, solid)
            caster = Lidar(lidar, PybulletRays(client), np.random.default_rng(seed))
            for threads in (0, 1):
                samples = []
                for _ in range(20):
                    t0 = time.perf_counter()
                    caster.scan(*task.start, num_threads=threads)
                    samples.append(time.perf_counter() - t0)
                variants[f"{scene}_threads{threads}"] = {
                    "median_ms": _percentile_ms(samples, 50),
                    "p90_ms": _percentile_ms(samples, 90),
                }
        finally:
            p.disconnect(physicsClientId=client)
    return {
        "world": w.name,
        "task": task.name,
        "lidar_rays": lidar.n_rays,
        "static_solids": len(w.solids()),
        "mesh_triangles": triangles,
        "dt_s": dt,
        "engine": engines[0],
        "scan_ms_median": _percentile_ms(scan_times[engines[0]], 50),
        "scan_ms_p90": _percentile_ms(scan_times[engines[0]], 90),
        "engines": {
            name: {"scan_ms_median": _percentile_ms(t, 50), "scan_ms_p90": _percentile_ms(t, 90)}
            for name, t in scan_times.items()
        },
        "engine_speedup": round(float(np.median(scan_times["pybullet"]) / np.median(scan_times["embree"])), 2),
        "engines_rays_compared": rays,
        "engines_rays_differing": differing,
        "engines_max_range_diff_m": max_diff,
        "points_per_scan_median": statistics.median(points),
        "step_ms_median": _percentile_ms(step_times, 50),
        "clearance_ms_median": _percentile_ms(clearance_times, 50),
        "sim_seconds": round(steps * dt, 6),
        "wall_seconds": round(wall, 3),
        "real_time_factor": round(steps * dt / wall, 2),
        "scan_variants": variants,
    }
