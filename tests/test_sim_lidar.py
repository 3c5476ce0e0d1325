"""Simulated LiDAR (services.sim.lidar): ranges against analytic ray intersections."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from services.sim.lidar import MAX_BATCH, Lidar, LidarConfig, add_merged_mesh, primitive_body, ray_directions
from services.sim.physics import Simulator
from services.sim.raycast import PybulletRays
from services.sim.tools import clearance_map
from shared.worlds import Box, Cylinder, DynamicObstacle, Task, World, load_world

EXACT = {"noise_std_m": 0.0, "nonrepetitive": False}


def _ray_box(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Slab-method entry distance of each ray into an axis-aligned box (inf: miss)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origin) / dirs, (hi - origin) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)


def _ray_cylinder(origin: np.ndarray, dirs: np.ndarray, cx: float, cy: float, r: float, h: float) -> np.ndarray:
    """Entry distance into an upright cylinder standing on the ground, side or top (inf: miss)."""
    ox, oy = origin[0] - cx, origin[1] - cy
    a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
    b = 2 * (ox * dirs[:, 0] + oy * dirs[:, 1])
    c = ox**2 + oy**2 - r**2
    disc = b**2 - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
        z_side = origin[2] + t_side * dirs[:, 2]
        side = np.where((disc >= 0) & (t_side > 0) & (z_side >= 0) & (z_side <= h), t_side, np.inf)
        t_top = (h - origin[2]) / dirs[:, 2]
        px, py = ox + t_top * dirs[:, 0], oy + t_top * dirs[:, 1]
        top = np.where((t_top > 0) & (px**2 + py**2 <= r**2), t_top, np.inf)
    return np.minimum(side, top)


def _ground(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)


def _sim(*solids: Box | Cylinder, **lidar: object) -> Simulator:
    world = World(
        name="l",
        boxes=tuple(s for s in solids if isinstance(s, Box)),
        cylinders=tuple(s for s in solids if isinstance(s, Cylinder)),
    )
    sim = Simulator(world, lidar=LidarConfig(**{**EXACT, **lidar}), seed=0)
    sim.reset(Task(name="t", kind="adhoc", start=(0.0, 0.0, 0.0), goals=[(1.0, 0.0)]))
    return sim


def test_pattern_size_and_default_resembles_l1() -> None:
    config = LidarConfig()
    dirs = ray_directions(config)
    assert config.n_rays == len(dirs) >= 5000
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    elevation = np.degrees(np.arcsin(dirs[:, 2]))
    assert elevation.min() == pytest.approx(-30.0) and elevation.max() == pytest.approx(60.0)
    assert 0.25 <= config.mount_xyz[2] <= 0.35 and config.mount_xyz[0] > 0.2


def test_ranges_to_box_and_ground_are_analytic() -> None:
    box = Box(center=(3.0, 0.5, 1.0), size=(1.0, 2.0, 2.0))
    with _sim(box) as sim:
        sim.teleport(0.0, 0.0, 0.3)
        lidar = sim._lidar
        origin, rotation = lidar.sensor_pose(0.0, 0.0, 0.3)
        ranges, dirs = lidar.ranges(origin, rotation)
        lo, hi = np.array(box.aabb()[:3]), np.array(box.aabb()[3:])
        expected = np.minimum(_ray_box(origin, dirs, lo, hi), _ground(origin, dirs))
        expected[expected > 30.0] = np.inf
        assert np.isfinite(expected).sum() > 2000 and (np.isfinite(_ray_box(origin, dirs, lo, hi))).sum() > 50
        assert np.array_equal(np.isfinite(ranges), np.isfinite(expected))
        finite = np.isfinite(expected)
        assert np.abs(ranges[finite] - expected[finite]).max() < 2e-3


def test_ranges_to_cylinder_are_analytic_within_tessellation() -> None:
    post = Cylinder(center=(2.0, -1.0), radius=0.5, height=1.0)
    with _sim(post, ground=False) as sim:
        lidar = sim._lidar
        origin, rotation = lidar.sensor_pose(0.0, 0.0, 0.0)
        ranges, dirs = lidar.ranges(origin, rotation)
        expected = _ray_cylinder(origin, dirs, 2.0, -1.0, 0.5, 1.0)
        hit = np.isfinite(expected)
        assert hit.sum() > 30
        # compare away from grazing incidence, where a 1.6 mm facet error stays small along the ray
        with np.errstate(invalid="ignore"):
            ox, oy = origin[0] + expected * dirs[:, 0] - 2.0, origin[1] + expected * dirs[:, 1] + 1.0
            incidence = -(dirs[:, 0] * ox + dirs[:, 1] * oy) / 0.5
        good = hit & (incidence > 0.4)
        assert good.sum() > 20
        assert np.abs(ranges[good] - expected[good]).max() < 5e-3
        assert (np.isfinite(ranges) == hit).mean() > 0.995  # only grazing rays may differ


def test_scan_points_noise_dropout_and_float32() -> None:
    wall = Box(center=(2.0, 0.0, 2.0), size=(0.2, 40.0, 4.0))
    with _sim(wall, ground=False, noise_std_m=0.02, dropout=0.2, channels=16, azimuth_samples=200) as sim:
        lidar = sim._lidar
        origin, rotation = lidar.sensor_pose(0.0, 0.0, 0.0)
        exact, dirs = lidar.ranges(origin, rotation)
        points = sim.scan()
        assert points.dtype == np.float32 and points.shape[1] == 3
        hits = np.isfinite(exact).sum()
        kept = len(points) / hits
        assert abs(kept - 0.8) < 4 * math.sqrt(0.16 / hits)
        # each point lies on its ray; its range error against the wall plane x = 1.9 has sigma 0.02
        offsets = points.astype(float) - origin
        measured = np.linalg.norm(offsets, axis=1)
        exact_range = (1.9 - origin[0]) / (offsets[:, 0] / measured)
        errors = measured - exact_range
        assert abs(errors.std() - 0.02) < 0.002 and abs(errors.mean()) < 0.002


def test_large_batches_lose_no_rays() -> None:
    room = [
        Box(center=(0.0, 3.0, 10.0), size=(6.2, 0.2, 20.0)),
        Box(center=(0.0, -3.0, 10.0), size=(6.2, 0.2, 20.0)),
        Box(center=(3.0, 0.0, 10.0), size=(0.2, 6.2, 20.0)),
        Box(center=(-3.0, 0.0, 10.0), size=(0.2, 6.2, 20.0)),
    ]
    config = {"channels": 128, "azimuth_samples": 200, "elevation_min_deg": -20.0, "elevation_max_deg": 70.0}
    with _sim(*room, **config) as sim:
        assert sim.lidar_config.n_rays > MAX_BATCH + 1
        assert len(sim.scan()) == sim.lidar_config.n_rays  # a closed room: every ray returns


def test_merged_mesh_and_primitive_bodies_agree() -> None:
    rng = np.random.default_rng(3)
    solids: list[Box | Cylinder] = [
        Box(center=(x, y), size=(0.6, 0.4, h), yaw=float(a))
        for x, y, h, a in zip(
            rng.uniform(-6, 6, 15), rng.uniform(-6, 6, 15), rng.uniform(0.2, 2, 15), rng.uniform(0, 3, 15), strict=True
        )
    ]
    solids += [Cylinder(center=(x, y), radius=0.3, height=1.0) for x, y in rng.uniform(-6, 6, (5, 2))]
    config = LidarConfig(**EXACT)
    results = []
    for merged in (True, False):
        client = p.connect(p.DIRECT)
        try:
            if merged:
                add_merged_mesh(client, solids)
            else:
                for s in solids:
                    primitive_body(client, s)
            lidar = Lidar(config, PybulletRays(client), np.random.default_rng(0))
            results.append(lidar.ranges(*lidar.sensor_pose(0.5, 0.2, 0.0))[0])
        finally:
            p.disconnect(physicsClientId=client)
    mesh, prim = results
    with np.errstate(invalid="ignore"):
        same = (np.isinf(mesh) & np.isinf(prim)) | (np.abs(mesh - prim) < 0.01)
    assert same.mean() > 0.995


def _engine_ranges(world: World, task: Task, poses: np.ndarray, engine: str) -> list[np.ndarray]:
    """Noise-free ranges of one engine from each pose (the dynamic obstacles at their time)."""
    out = []
    with Simulator(world, lidar=LidarConfig(engine=engine, **EXACT), seed=0) as sim:
        sim.reset(task)
        for x, y, yaw, t in poses:
            sim.teleport(float(x), float(y), float(yaw))
            sim._move_dynamic(float(t))
            sim.place_ray_obstacles()
            out.append(sim._lidar.ranges(*sim._lidar.sensor_pose(float(x), float(y), float(yaw)))[0])
    return out


@pytest.mark.parametrize("world_name", ["E2", "E3"])
def test_embree_returns_equal_pybullets(world_name: str) -> None:
    """The Embree engine on the merged static mesh gives pybullet's rayTestBatch returns: every ray
    within 1 mm, and (Bullet's own formula, edge tolerance and BVH bounds) bit for bit."""
    world = load_world(world_name)
    task = world.tasks[0]
    free = clearance_map(world)  # poses in free space: inside a solid, rays meet its bottom at the ground's range
    xs, ys = free.centres()
    rows, cols = np.nonzero(free.distance >= 0.4)
    pick = np.random.default_rng(7).choice(len(rows), 25, replace=False)
    yaws = np.linspace(-math.pi, math.pi, 25, endpoint=False)
    poses = np.column_stack((xs[cols[pick]], ys[rows[pick]], yaws, np.zeros(25)))
    embree = np.concatenate(_engine_ranges(world, task, poses, "embree"))
    bullet = np.concatenate(_engine_ranges(world, task, poses, "pybullet"))
    assert np.array_equal(np.isfinite(embree), np.isfinite(bullet))
    finite = np.isfinite(bullet)
    assert finite.sum() > 0.5 * len(bullet)
    assert np.abs(embree[finite] - bullet[finite]).max() <= 1e-3
    assert (embree == bullet).mean() >= 0.9999  # measured: all of them


def test_dynamic_obstacles_are_cast_exactly() -> None:
    """A box turned about z and an upright cylinder, as dynamic obstacles: the Embree engine's
    returns are the exact analytic ones; pybullet's convex casts agree within a few millimetres
    away from the silhouettes."""
    cart = DynamicObstacle(shape="box", size=(0.8, 0.5), height=1.0, yaw=0.4, waypoints=[(2.5, 0.5)])
    person = DynamicObstacle(shape="cylinder", radius=0.3, height=1.7, waypoints=[(1.5, -1.5)])
    world = World(name="d", boxes=(Box(center=(30.0, 30.0), size=(0.1, 0.1, 0.1)),))
    task = Task(name="t", kind="adhoc", start=(0.0, 0.0, 0.0), goals=[(1.0, 0.0)], dynamic=[cart, person])
    poses = np.array([[0.0, 0.0, 0.0, 1.0]])
    (embree,) = _engine_ranges(world, task, poses, "embree")
    (bullet,) = _engine_ranges(world, task, poses, "pybullet")
    with Simulator(world, lidar=LidarConfig(**EXACT), seed=0) as sim:
        sim.reset(task)
        origin, rotation = sim._lidar.sensor_pose(0.0, 0.0, 0.0)
        dirs = sim._lidar.directions @ rotation.T
    # the cart in its own frame (turned by -yaw about its centre) is an axis-aligned box
    c, s = math.cos(0.4), math.sin(0.4)
    turn = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    local_origin = turn @ (origin - np.array([2.5, 0.5, 0.5]))
    box = _ray_box(local_origin, dirs @ turn.T, np.array([-0.4, -0.25, -0.5]), np.array([0.4, 0.25, 0.5]))
    expected = np.minimum(np.minimum(box, _ray_cylinder(origin, dirs, 1.5, -1.5, 0.3, 1.7)), _ground(origin, dirs))
    expected[expected > 30.0] = np.inf
    hit = np.isfinite(box) | np.isfinite(_ray_cylinder(origin, dirs, 1.5, -1.5, 0.3, 1.7))
    assert hit.sum() > 200
    assert np.array_equal(np.isfinite(embree), np.isfinite(expected))
    assert np.abs(embree[hit] - expected[hit]).max() < 1e-9
    with np.errstate(invalid="ignore"):
        both = hit & np.isfinite(bullet) & (np.abs(bullet - expected) < 0.05)  # away from the silhouettes
    assert both.mean() > 0.95 * hit.mean() and np.abs(bullet[both] - embree[both]).max() < 0.01
