"""Kinematic simulator (services.sim.physics): motion response, contact, clearance, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.lidar import LidarConfig
from services.sim.physics import CONTACT_REACH_M, RobotConfig, SimError, Simulator, se2_integrate, wrap_angle
from shared.footprint import Footprint
from shared.worlds import Box, Cylinder, DynamicObstacle, Task, World

NO_LAG = RobotConfig(tau_v_s=0.0, tau_w_s=0.0, accel_max=1e6, alpha_max=1e6)
SMALL_LIDAR = LidarConfig(channels=4, azimuth_samples=90)


def _world(*solids: Box | Cylinder) -> World:
    return World(
        name="t",
        boxes=tuple(s for s in solids if isinstance(s, Box)),
        cylinders=tuple(s for s in solids if isinstance(s, Cylinder)),
    )


def _task(x: float = 0.0, y: float = 0.0, yaw: float = 0.0, **kw: object) -> Task:
    return Task(name="t", kind="adhoc", start=(x, y, yaw), goals=[(x + 5.0, y)], **kw)


def test_se2_integration_matches_fine_euler() -> None:
    x, y, yaw = se2_integrate(1.0, -2.0, 0.4, 0.8, 0.3, 1.2, 2.0)
    ex, ey, eyaw = 1.0, -2.0, 0.4
    n = 200000
    h = 2.0 / n
    for _ in range(n):
        c, s = math.cos(eyaw), math.sin(eyaw)
        ex, ey, eyaw = ex + h * (c * 0.8 - s * 0.3), ey + h * (s * 0.8 + c * 0.3), eyaw + h * 1.2
    assert (x, y) == pytest.approx((ex, ey), abs=1e-4)
    assert yaw == pytest.approx(wrap_angle(eyaw), abs=1e-9)
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_first_order_lag_and_acceleration_limit() -> None:
    world = _world()
    with Simulator(world, RobotConfig(tau_v_s=0.12, tau_w_s=0.10, accel_max=1e6, alpha_max=1e6), SMALL_LIDAR) as sim:
        sim.reset(_task())
        for k in range(1, 11):
            sim.step((0.6, 0.0, 1.0), 0.01)
            t = 0.01 * k
            assert sim.state.vx == pytest.approx(0.6 * (1 - math.exp(-t / 0.12)), rel=1e-9)
            assert sim.state.omega == pytest.approx(1.0 * (1 - math.exp(-t / 0.10)), rel=1e-9)
    with Simulator(world, RobotConfig(tau_v_s=0.0, tau_w_s=0.0, accel_max=2.0, alpha_max=4.0), SMALL_LIDAR) as sim:
        sim.reset(_task())
        sim.step((1.0, -1.0, 5.0), 0.1)
        assert (sim.state.vx, sim.state.vy, sim.state.omega) == pytest.approx((0.2, -0.2, 0.4))
        for _ in range(50):
            sim.step((5.0, 0.0, 0.0), 0.1)
        assert sim.state.vx == pytest.approx(RobotConfig().vx_max)  # saturated


def test_straight_drive_and_rotation_kinematics() -> None:
    with Simulator(_world(), NO_LAG, SMALL_LIDAR) as sim:
        sim.reset(_task(1.0, 1.0, math.pi / 2))
        for _ in range(100):
            assert not sim.step((0.5, 0.0, 0.0), 0.02)
        s = sim.state
        assert (s.x, s.y, s.yaw, s.t) == pytest.approx((1.0, 2.0, math.pi / 2, 2.0))
        for _ in range(50):
            sim.step((0.0, 0.4, 0.0), 0.02)  # body y is world -x at yaw pi/2
        assert (sim.state.x, sim.state.y) == pytest.approx((0.6, 2.0))


def test_collision_with_wall_at_analytic_distance() -> None:
    wall = Box(center=(3.0, 0.0, 0.5), size=(0.2, 4.0, 1.0))  # near face at x = 2.9
    with Simulator(_world(wall), NO_LAG, SMALL_LIDAR) as sim:
        sim.reset(_task())
        assert sim.clearance() == pytest.approx(2.9 - 0.35, abs=1e-6)
        collided = False
        for _ in range(400):
            if sim.step((0.5, 0.0, 0.0), 0.02):
                collided = True
                break
        assert collided
        # stopped at the last free sub-step, within one sub-step of contact, at rest
        assert 2.9 - 0.35 - 0.05 <= sim.state.x <= 2.9 - 0.35
        assert sim.state.vx == 0.0 and sim.clearance() <= 0.05
        assert sim.step((0.5, 0.0, 0.0), 0.02)  # still blocked


def test_the_body_is_the_params_footprint_and_min_clearance_is_its_closest_approach() -> None:
    post = Cylinder(center=(2.0, 0.4), radius=0.05, height=1.0)  # beside the path: 0.35 - 0.05 from its centre line
    default, long = Footprint(), Footprint(length_m=0.70, width_m=0.75)
    for body, hits in ((default, False), (long, True)):
        with Simulator(_world(post), NO_LAG, SMALL_LIDAR, footprint=body) as sim:
            sim.reset(_task())
            assert sim.min_clearance == CONTACT_REACH_M  # the post is 1.66 m away: beyond the cap
            collided = any(sim.step((0.5, 0.0, 0.0), 0.02) for _ in range(250))
            assert collided == hits
            # closest approach: passing the post side on, 0.4 - 0.05 - half width (sub-steps of 1 cm)
            expected = 0.0 if hits else 0.4 - 0.05 - body.half_width_m
            assert sim.min_clearance == pytest.approx(expected, abs=1e-3)


def test_low_obstacle_collides_and_high_one_does_not() -> None:
    low = Box(center=(1.0, 0.0), size=(0.3, 1.0, 0.1))
    overhead = Box(center=(1.0, 2.0, 1.0), size=(0.3, 1.0, 0.2))  # bottom at 0.9 m, robot is 0.4 m tall
    with Simulator(_world(low, overhead), NO_LAG, SMALL_LIDAR) as sim:
        sim.reset(_task())
        assert any(sim.step((0.5, 0.0, 0.0), 0.02) for _ in range(100))
        sim.reset(_task(0.0, 2.0))
        assert not any(sim.step((0.5, 0.0, 0.0), 0.02) for _ in range(200))
        assert sim.state.x == pytest.approx(2.0)


def test_clearance_to_cylinder_and_rotated_robot() -> None:
    post = Cylinder(center=(0.0, 2.0), radius=0.5, height=1.0)
    with Simulator(_world(post), NO_LAG, SMALL_LIDAR) as sim:
        sim.reset(_task())
        assert sim.clearance() == pytest.approx(2.0 - 0.5 - 0.155, abs=1e-6)
        sim.teleport(0.0, 0.0, math.pi / 2)
        assert sim.clearance() == pytest.approx(2.0 - 0.5 - 0.35, abs=1e-6)
        sim.teleport(0.0, -10.0, 0.0)
        assert sim.clearance() == RobotConfig().clearance_cap_m


def test_dynamic_obstacle_appears_and_hits_a_standing_robot() -> None:
    walker = DynamicObstacle(shape="cylinder", radius=0.3, waypoints=[(0.0, 3.0), (0.0, -3.0)], speed=1.0, t_appear=1.0)
    task = _task(dynamic=[walker])
    with Simulator(_world(), NO_LAG, SMALL_LIDAR) as sim:
        sim.reset(task)
        assert sim.dynamic_positions() == {"0": None}
        hit_at = None
        for k in range(400):
            if sim.step((0.0, 0.0, 0.0), 0.01):
                hit_at = (k + 1) * 0.01
                break
        # contact when the walker's edge reaches the robot's side at y = 0.155: 3 - 0.455 m walked
        assert hit_at == pytest.approx(1.0 + 3.0 - 0.455, abs=0.011)
        sim.reset(task)  # bodies are recreated, time restarts
        assert sim.time == 0.0 and sim.clearance() == RobotConfig().clearance_cap_m


def test_determinism_and_independent_clients() -> None:
    world = _world(Box(center=(3.0, 0.0), size=(1.0, 1.0, 1.0)))
    noisy = RobotConfig(odom_velocity_noise=0.05, odom_scale_error=0.05, odom_yaw_drift=0.02)
    lidar = LidarConfig(channels=8, azimuth_samples=60, noise_std_m=0.02, dropout=0.1)
    runs = []
    for seed in (7, 7, 8):
        with Simulator(world, noisy, lidar, seed=seed) as sim, Simulator(world, noisy, lidar, seed=99) as other:
            sim.reset(_task())
            other.reset(_task(0.0, 1.0))
            for _ in range(50):
                sim.step((0.3, 0.0, 0.1), 0.05)
                other.step((0.2, 0.0, -0.1), 0.05)
            odom = sim.odometry()
            runs.append((np.array([odom.x, odom.y, odom.yaw]), sim.scan()))
            truth = sim.state
            assert math.hypot(odom.x - truth.x, odom.y - truth.y) > 1e-4  # the odometry drifted
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0], runs[2][0])
    # a seeded reset replays the episode whatever ran before
    with Simulator(world, noisy, lidar, seed=1) as a, Simulator(world, noisy, lidar, seed=2) as b:
        b.reset(_task())
        b.step((0.3, 0.0, 0.0), 0.1)
        b.scan()
        scans = []
        for sim in (a, b):
            sim.reset(_task(), seed=5)
            sim.step((0.3, 0.0, 0.1), 0.1)
            scans.append(sim.scan())
        assert np.array_equal(scans[0], scans[1]) and a.odometry() == b.odometry()


def test_ground_truth_odometry_by_default_and_errors() -> None:
    with Simulator(_world(), RobotConfig(), SMALL_LIDAR) as sim:
        with pytest.raises(SimError, match="reset"):
            sim.step((0.1, 0.0, 0.0), 0.1)
        sim.reset(_task())
        sim.step((0.4, 0.1, 0.2), 0.1)
        assert sim.odometry() == sim.state
        with pytest.raises(SimError, match="finite"):
            sim.step((math.nan, 0.0, 0.0), 0.1)
        with pytest.raises(SimError, match="dt"):
            sim.step((0.1, 0.0, 0.0), 0.0)
    with pytest.raises(SimError, match="closed"):
        sim.scan()
