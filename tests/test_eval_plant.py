"""The perturbed plant of ``navstack eval`` (E4*): profiles, the crossing pedestrian, the ground-truth
route it is placed on, the odometry-frame cloud, and the sim refusing an unknown plant."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from functools import cache

import numpy as np
import pytest
import zenoh

from services.sim.physics import RobotState
from services.sim.plant import (
    APPEAR_CLEAR_M,
    PEDESTRIAN_RADIUS_M,
    PEDESTRIAN_SPEEDS,
    PLANTS,
    ROBOT_SPEED_ESTIMATE,
    ROBOT_SPEED_MAX,
    START_CLEAR_M,
    WALL_MARGIN_M,
    PlantError,
    crossing_pedestrian,
    plant_profile,
    plant_task,
)
from services.sim.route import Route, reference_route
from services.sim.service import seen_from_odometry
from services.sim.tools import ROBOT_RADIUS_M, blocking_footprints, polygon_distance
from shared.schemas import EpisodeRequest, StackKeys, encode
from shared.schemas.messages import PLANT_NAMES
from shared.worlds import SHIPPED_WORLDS, load_world
from tests.conftest import REPO

TASKS = [(w, t.name) for w in SHIPPED_WORLDS for t in load_world(w).tasks]


@cache
def _route(world_name: str, task_name: str) -> Route:
    """The task's ground-truth route, found once for both tests that check it."""
    world = load_world(world_name)
    return reference_route(world, world.task(task_name))


def _clearance(world_name: str, points: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the nearest blocking footprint (independent of the route's map)."""
    world = load_world(world_name)
    return np.min([polygon_distance(points, fp) for fp in blocking_footprints(world)], axis=0)


def test_profiles_are_the_brief_s_and_unknown_names_are_refused() -> None:
    nominal, perturbed = plant_profile("nominal"), plant_profile("perturbed")
    assert not nominal.pedestrian and not nominal.robot.noisy_odometry and nominal.lidar.dropout == 0.0
    assert (perturbed.robot.tau_v_s, perturbed.robot.tau_w_s, perturbed.lidar.dropout) == (0.25, 0.20, 0.10)
    assert perturbed.robot.odom_velocity_noise > 0 and perturbed.robot.odom_scale_error > 0
    assert perturbed.robot.odom_yaw_drift > 0 and perturbed.pedestrian
    with pytest.raises(PlantError, match=r"unknown plant 'sunny' \(plants: nominal, perturbed\)"):
        plant_profile("sunny")
    assert tuple(PLANTS) == PLANT_NAMES, "the names the CLI and the request schema offer"


@pytest.mark.parametrize(("world_name", "task_name"), TASKS)
def test_reference_route_keeps_off_every_solid(world_name: str, task_name: str) -> None:
    task = load_world(world_name).task(task_name)
    route = _route(world_name, task_name)
    assert np.allclose(route.points[0], task.start[:2]) and np.allclose(route.points[-1], task.goals[-1])
    assert route.length >= task.d0 - 0.15  # only the half-cell snaps at the goals may cut the polyline
    inner = route.points[5:-5]  # the ends may start next to a wall
    if len(inner):
        assert _clearance(world_name, inner).min() >= ROBOT_RADIUS_M - 0.15


@pytest.mark.parametrize(("world_name", "task_name"), TASKS)
def test_pedestrian_crosses_the_route_when_the_robot_is_due(world_name: str, task_name: str) -> None:
    world = load_world(world_name)
    task = world.task(task_name)
    route = _route(world_name, task_name)
    walker = crossing_pedestrian(world, task, route)
    if walker is None:
        # only routes through aisles too narrow to pass a person in go without one
        assert _clearance(world_name, route.points[5:-5]).max() < 1.5
        return
    a, b = (np.asarray(p) for p in walker.waypoints)
    samples = a + np.linspace(0.0, 1.0, 101)[:, None] * (b - a)
    # never inside or against a solid, inside the world, away from the start
    assert _clearance(world_name, samples).min() >= PEDESTRIAN_RADIUS_M + WALL_MARGIN_M - 0.1
    xmin, ymin, xmax, ymax = world.bounds
    assert np.all((samples >= (xmin, ymin)) & (samples <= (xmax, ymax)))
    assert np.linalg.norm(samples - task.start[:2], axis=1).min() >= START_CLEAR_M - 1e-6
    # the walk crosses the route, and the pedestrian is on it when a robot at the estimated speed arrives
    crossings = np.flatnonzero(np.linalg.norm(samples[:, None, :] - route.points[None], axis=2).min(axis=0) < 0.15)
    assert crossings.size  # (a zigzag route may pass the walk more than once)
    low, high = PEDESTRIAN_SPEEDS
    timed = [walker.position(route.arc[j] / ROBOT_SPEED_ESTIMATE) for j in crossings]
    on_route = [
        p is not None and np.linalg.norm(np.asarray(p) - route.points[j]) < 0.3
        for p, j in zip(timed, crossings, strict=True)
    ]
    assert any(on_route) or walker.speed in (low, high)  # on time, unless its speed had to be clamped
    # when it appears, the robot (at most ROBOT_SPEED_MAX fast along the route) is nowhere near it
    reachable = route.points[route.arc <= ROBOT_SPEED_MAX * walker.t_appear + 1e-9]
    assert np.linalg.norm(reachable - a, axis=1).min() >= APPEAR_CLEAR_M - 1e-6
    assert walker.repeat == "stop" and walker.position(1e4) == pytest.approx(tuple(b))


def test_the_perturbed_plant_adds_the_pedestrian_to_a_copy_of_the_task() -> None:
    world = load_world("E2")
    task = world.task("e2_dynamic")
    assert plant_task(world, task, plant_profile("nominal")) is task
    perturbed = plant_task(world, task, plant_profile("perturbed"))
    assert [d.name for d in perturbed.dynamic] == [*(d.name for d in task.dynamic), "pedestrian"]
    assert len(task.dynamic) == 1  # the world's own task is untouched
    assert all(plant_task(world, t, plant_profile("perturbed")).dynamic for t in world.tasks)


def test_cloud_follows_the_odometry_pose() -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform(-5, 5, (50, 3)).astype(np.float32)
    truth = RobotState(1.0, 0.5, -0.2, 0.3, 0.0, 0.0, 0.0)
    assert seen_from_odometry(points, truth, truth) is points
    odom = RobotState(1.0, 0.9, 0.1, 0.45, 0.0, 0.0, 0.0)
    moved = seen_from_odometry(points, truth, odom)

    def in_body(p: np.ndarray, pose: RobotState) -> np.ndarray:
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        d = p[:, :2] - (pose.x, pose.y)
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])

    # what the sensor measured relative to the true pose, the stack sees relative to its odometry
    np.testing.assert_allclose(in_body(moved, odom), in_body(points, truth), atol=1e-5)
    np.testing.assert_array_equal(moved[:, 2], points[:, 2])


def test_sim_refuses_an_unknown_plant_with_a_clear_error(router: zenoh.Session, endpoint: str) -> None:
    keys = StackKeys("plantcheck")
    sim = subprocess.Popen(
        [sys.executable, "-m", "services.sim", "--namespace", keys.namespace, "--connect", endpoint, "--lockstep"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        request = encode(EpisodeRequest(world="E2", task="e2_smoke", plant="sunny"))
        deadline = time.monotonic() + 60.0
        errors: list[str] = []
        while not errors and time.monotonic() < deadline:
            for reply in router.get(keys.episode_run, payload=request, timeout=5.0):
                assert reply.ok is None, "the sim ran an episode with an unknown plant"
                errors.append(reply.err.payload.to_bytes().decode())
            if not errors:
                time.sleep(0.3)
        assert errors and "unknown plant 'sunny' (plants: nominal, perturbed)" in errors[0]
    finally:
        sim.terminate()
        sim.wait(10)
