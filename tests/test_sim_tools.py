"""World inspection and benchmarks (services.sim.tools)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.sim.bench import bench_sim
from services.sim.tools import bottleneck_clearance, clearance_map, polygon_distance, world_info, world_show
from shared.worlds import Box, Cylinder, World


def test_polygon_distance_against_brute_force() -> None:
    rng = np.random.default_rng(2)
    box = Box(center=(1.0, 1.0), size=(2.0, 1.0, 1.0), yaw=0.6)
    poly = box.footprint
    points = rng.uniform(-2, 4, (200, 2))
    t = np.linspace(0, 1, 4001)[:, None]
    boundary = np.vstack([a + t * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)])
    brute = np.linalg.norm(points[:, None] - boundary[None], axis=2).min(axis=1)
    local = (points - [1.0, 1.0]) @ np.array([[math.cos(0.6), -math.sin(0.6)], [math.sin(0.6), math.cos(0.6)]])
    inside = (np.abs(local[:, 0]) < 1.0) & (np.abs(local[:, 1]) < 0.5)
    got = polygon_distance(points, poly)
    assert np.all(got[inside] == 0.0)
    assert np.allclose(got[~inside], brute[~inside], atol=1e-3)


def test_clearance_map_and_bottleneck_of_a_known_gap() -> None:
    # two walls leave a 1.2 m gap at x in [-0.6, 0.6]; a high beam above the robot does not block
    world = World(
        name="gap",
        bounds=(-5.0, -3.0, 5.0, 3.0),
        boxes=(
            Box(center=(-2.8, 0.0), size=(4.4, 0.2, 1.0)),
            Box(center=(2.8, 0.0), size=(4.4, 0.2, 1.0)),
            Box(center=(0.0, 0.0, 2.0), size=(0.5, 0.5, 0.2)),
        ),
        cylinders=(Cylinder(center=(0.0, 2.0), radius=0.5, height=1.0),),
    )
    cmap = clearance_map(world, resolution=0.05)
    xs, ys = cmap.centres()
    i, j = int(np.argmin(np.abs(ys - 1.0))), int(np.argmin(np.abs(xs - 0.0)))
    # nearest is the cylinder (the tessellated footprint is within 1 mm of the circle)
    assert cmap.distance[i, j] == pytest.approx(math.hypot(xs[j], ys[i] - 2.0) - 0.5, abs=1e-3)
    width = 2.0 * bottleneck_clearance(cmap, (0.0, -2.0), (-3.0, 1.5))
    assert width == pytest.approx(1.2, abs=0.05)
    info = world_info(world)
    assert info["obstacle_count"] == 4 and info["bbox"] == pytest.approx([-5.0, -0.25, 0.0, 5.0, 2.5, 2.1])
    assert 0.0 < info["free_space"]["robot_free_area_fraction"] < info["free_space"]["free_area_fraction"] < 1.0


def test_world_info_and_show_on_shipped_world(tmp_path: Path) -> None:
    info = world_info("E2")
    json.dumps(info)
    assert info["task_count"] == len(info["tasks"]) and info["suites"]["train"] == 4
    assert 0.85 <= info["free_space"]["narrowest_passage_m"] <= 1.1
    png = world_show("E3", tmp_path / "e3.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_sim_reports_timings() -> None:
    result = bench_sim("E1", seconds=0.5)
    json.dumps(result)
    assert result["lidar_rays"] >= 5000 and result["real_time_factor"] > 0
    assert set(result["scan_variants"]) == {
        "merged_mesh_threads0",
        "merged_mesh_threads1",
        "separate_bodies_threads0",
        "separate_bodies_threads1",
    }
    assert result["scan_ms_p90"] >= result["scan_ms_median"] > 0
    # the default Embree engine and pybullet, side by side on the same scans: the same returns
    assert result["engine"] == "embree" and set(result["engines"]) == {"embree", "pybullet"}
    assert result["engines_rays_compared"] >= 5 * result["lidar_rays"]
    assert result["engines_max_range_diff_m"] <= 1e-3
