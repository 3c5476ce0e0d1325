"""The sim's public API for the layers above it: what the sim knows of a world and a task
without running an episode.

``navstack eval`` draws its figures from these: the ground-truth route of the footprint
(:mod:`services.sim.route`), the pedestrian a plant adds (:mod:`services.sim.plant`) and the
LiDAR returns of the static world seen from given poses. The rest of the sim is its own.
"""

from __future__ import annotations

import numpy as np

from services.sim.episode import GROUND_Z_M, MAX_Z_M
from services.sim.physics import Simulator
from services.sim.plant import crossing_pedestrian, plant_profile
from services.sim.route import Route, RouteError, reference_route
from shared.worlds import Task, World

__all__ = ["Route", "ground_truth_route", "pedestrian_walk", "plant_description", "static_returns"]


def ground_truth_route(world: World, task: Task) -> Route | None:
    """The shortest collision-free route of the true footprint on the known world, None where
    the task has none (:func:`services.sim.route.reference_route`)."""
    try:
        return reference_route(world, task)
    except RouteError:
        return None


def plant_description(plant: str) -> str:
    """What the plant ``plant`` changes from the nominal one, in words and its own numbers."""
    return plant_profile(plant).description


def pedestrian_walk(world: World, task: Task, plant: str, route: Route | None = None) -> np.ndarray | None:
    """The waypoints (K, 2) [m] of the pedestrian that ``plant`` sends across the task's route
    (``route``: the task's ground-truth route, computed when not given); None when the plant adds
    none or none fits (:func:`services.sim.plant.crossing_pedestrian`)."""
    if not plant_profile(plant).pedestrian:
        return None
    walker = crossing_pedestrian(world, task, route)
    return None if walker is None else np.asarray(walker.waypoints)


def static_returns(world: World, task: Task, poses: np.ndarray, plant: str) -> np.ndarray:
    """LiDAR returns (N, 2) [m] of the static world (no dynamic obstacles) from each pose (x, y, yaw)
    of ``poses`` (P, 3), with the plant's LiDAR without ground returns or the non-repetitive turn,
    at the heights the episode counts as obstacles."""
    lidar = plant_profile(plant).lidar.model_copy(update={"ground": False, "nonrepetitive": False})
    clouds = [np.zeros((0, 2))]
    with Simulator(world, lidar=lidar) as sim:
        sim.reset(task.model_copy(update={"dynamic": []}), seed=0)
        for x, y, yaw in np.asarray(poses, dtype=float).reshape(-1, 3):
            sim.teleport(float(x), float(y), float(yaw))
            points = sim.scan()
            clouds.append(points[(points[:, 2] > GROUND_Z_M) & (points[:, 2] <= MAX_Z_M), :2])
    return np.vstack(clouds)
