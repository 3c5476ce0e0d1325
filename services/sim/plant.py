"""Plant profiles: which robot, sensor and extra traffic the sim simulates, by name.

The paper's phase 3 ran the tuned and the hand-tuned weights on the real Go2 in a laboratory room
with moving people (E4). Our proxy for it is the ``perturbed`` plant: the same worlds, but a robot
that responds more slowly than the MPC's model assumes (first-order lag tau_v 0.25 s and tau_w
0.20 s against the model's 0.12 s and 0.10 s), odometry with white velocity noise, a per-episode
speed scale error and yaw-rate drift, a LiDAR that loses 10% of its returns and measures with
twice the range noise, and a pedestrian who walks across the robot's route just before the
robot gets there (:func:`crossing_pedestrian`). ``nominal`` is the sim's default robot and sensor.

An ``EpisodeRequest`` names its plant (``plant = "nominal" | "perturbed"``); the sim looks the
name up with :func:`plant_profile`, which refuses unknown names with a one-line
:class:`PlantError`; :func:`plant_task` is the task with the plant's pedestrian added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.sim.lidar import LidarConfig
from services.sim.physics import RobotConfig
from services.sim.route import Route, reference_route
from shared.worlds import DynamicObstacle, Task, World

PEDESTRIAN_RADIUS_M = 0.25  # [m] a person seen from above
PEDESTRIAN_HEIGHT_M = 1.75  # [m]
PEDESTRIAN_SPEEDS = (0.3, 1.2)  # [m/s] slowest stroll and fastest walk
ROBOT_SPEED_ESTIMATE = 0.6  # [m/s] to time the crossing: the MPC's cruise speed v_ref
ROBOT_SPEED_MAX = 1.0  # [m/s] the robot is assumed never faster than this (the tracker clamps 0.8)
APPEAR_DISTANCE_M = 2.5  # [m] of route the robot has still to go when the pedestrian appears
APPEAR_CLEAR_M = 1.5  # [m] ... and no route point the robot may have reached is closer than this
CROSSING_MAX_M = 2.5  # [m] the pedestrian walks at most this far either side of the route
CROSSING_MIN_M = 0.5  # [m] shortest walk across the route (a narrow aisle)
CROSSING_GOOD_M = 2.0  # [m] walks at least this long are all as good
WALL_MARGIN_M = 0.10  # [m] free space kept between the pedestrian and any solid
START_CLEAR_M = 2.0  # [m] the pedestrian's walk stays at least this far from the start
GOAL_CLEAR_M = 1.0  # [m] ... and from every goal
_STEP_M = 0.05  # [m] sampling step of the free-space search
_FRACTIONS = tuple(0.5 + sign * k * 0.05 for k in range(9) for sign in ((1,) if k == 0 else (-1, 1)))  # of the route


class PlantError(ValueError):
    """An unknown plant name; one line naming the known ones."""


@dataclass(frozen=True)
class PlantProfile:
    """What the sim simulates: robot response and odometry, LiDAR, and whether a pedestrian crosses."""

    name: str
    robot: RobotConfig
    lidar: LidarConfig
    pedestrian: bool

    @property
    def description(self) -> str:
        """What differs from the nominal plant, in words and the profile's own numbers."""
        r, n, lidar = self.robot, RobotConfig(), self.lidar
        parts = []
        if (r.tau_v_s, r.tau_w_s) != (n.tau_v_s, n.tau_w_s):
            parts.append(f"actuation lag tau_v {r.tau_v_s:g} s / tau_w {r.tau_w_s:g} s")
        if r.noisy_odometry:
            parts.append(
                f"odometry velocity noise sigma {r.odom_velocity_noise:g} m/s (rad/s), speed scale error sigma "
                f"{r.odom_scale_error:.0%}, yaw-rate drift sigma {r.odom_yaw_drift:g} rad/s"
            )
        if lidar.dropout:
            parts.append(f"LiDAR dropout {lidar.dropout:.0%}, range noise sigma {lidar.noise_std_m:g} m")
        if self.pedestrian:
            parts.append("a pedestrian crossing the route")
        return ", ".join(parts) or "the sim's default robot and LiDAR"


PLANTS: dict[str, PlantProfile] = {
    "nominal": PlantProfile("nominal", RobotConfig(), LidarConfig(), False),
    "perturbed": PlantProfile(
        "perturbed",
        RobotConfig(
            tau_v_s=0.25,
            tau_w_s=0.20,
            odom_velocity_noise=0.02,  # [m/s], [rad/s]
            odom_scale_error=0.02,  # [-]
            odom_yaw_drift=0.002,  # [rad/s]
        ),
        LidarConfig(dropout=0.10, noise_std_m=0.02),
        True,
    ),
}


def plant_profile(name: str) -> PlantProfile:
    """The profile called ``name``; a :class:`PlantError` naming the known ones otherwise."""
    try:
        return PLANTS[name]
    except KeyError:
        raise PlantError(f"unknown plant {name!r} (plants: {', '.join(PLANTS)})") from None


def _free_extent(
    route: Route,
    bounds: tuple[float, float, float, float] | None,
    centre: np.ndarray,
    direction: np.ndarray,
    need: float,
) -> float:
    """How far [m] from ``centre`` along ``direction`` a disc keeps ``need`` clearance from solids
    and the world's bounds (at most CROSSING_MAX_M)."""
    steps = np.arange(1, int(round(CROSSING_MAX_M / _STEP_M)) + 1) * _STEP_M
    points = centre + steps[:, None] * direction
    room = route.clearance_at(points)
    if bounds is not None:
        xmin, ymin, xmax, ymax = bounds
        edge = np.minimum.reduce([points[:, 0] - xmin, xmax - points[:, 0], points[:, 1] - ymin, ymax - points[:, 1]])
        room = np.minimum(room, edge)
    blocked = np.flatnonzero(room < need)
    count = int(blocked[0]) if blocked.size else len(steps)
    return float(steps[count - 1]) if count else 0.0


def _segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance [m] from ``point`` to the segment a-b."""
    ab = b - a
    t = float(np.clip(np.dot(point - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(point - (a + t * ab)))


def crossing_pedestrian(world: World, task: Task, route: Route | None = None) -> DynamicObstacle | None:
    """A pedestrian who walks once across the robot's route, timed to meet the robot, then stands.

    The route is the task's ground-truth footprint route on the known map (:mod:`services.sim.route`),
    so the pedestrian stands where the robot will really pass. It walks the normal of the route at
    a crossing point, as far as the walls and the world's bounds allow (at most CROSSING_MAX_M
    either side). The crossing point is the middle of the route, or the fraction of it nearest
    the middle (in steps of 5%) that is at least GOAL_CLEAR_M from every goal, whose walk stays
    START_CLEAR_M from the start and is at least CROSSING_GOOD_M long; where no point allows
    that, the one with the longest walk (at least CROSSING_MIN_M). A route that runs only through
    aisles too narrow to pass a person in (the serpentine of E3) gets no pedestrian: None.

    The pedestrian appears at the end of its walk on the roomier side while the robot still has
    APPEAR_DISTANCE_M of route to go (assuming it is never faster than ROBOT_SPEED_MAX) and no
    route point the robot may have reached is within APPEAR_CLEAR_M, so it never pops up next to
    the robot; it walks at the speed (within PEDESTRIAN_SPEEDS) that
    brings it onto the route when a robot cruising at ROBOT_SPEED_ESTIMATE gets there, on to
    the other end, and stays there: a person who has crossed and stopped.
    """
    route = route or reference_route(world, task)
    need = PEDESTRIAN_RADIUS_M + WALL_MARGIN_M
    start = np.asarray(task.start[:2], dtype=float)
    goals = np.asarray(task.goals, dtype=float)
    candidates: list[tuple[float, float, np.ndarray, np.ndarray]] = []  # (arc length, walk, two ends)
    for fraction in _FRACTIONS:
        s = fraction * route.length
        centre, tangent = route.at(s)
        normal = np.array([-tangent[1], tangent[0]])
        if np.min(np.linalg.norm(goals - centre, axis=1)) < GOAL_CLEAR_M or route.clearance_at(centre)[0] < need:
            continue
        left = _free_extent(route, world.bounds, centre, normal, need)
        right = _free_extent(route, world.bounds, centre, -normal, need)
        end_a, end_b = centre - right * normal, centre + left * normal
        if left + right >= CROSSING_MIN_M and _segment_distance(start, end_a, end_b) >= START_CLEAR_M:
            candidates.append((s, left + right, end_a, end_b))
    for s, _, end_a, end_b in sorted(candidates, key=lambda c: -min(c[1], CROSSING_GOOD_M)):  # stable: best first
        centre = route.at(s)[0]
        if np.linalg.norm(end_b - centre) > np.linalg.norm(end_a - centre):
            end_a, end_b = end_b, end_a  # come from the roomier side, farthest from the route
        t_appear = max(0.0, (s - APPEAR_DISTANCE_M) / ROBOT_SPEED_MAX)  # [s]
        reachable = route.points[route.arc <= ROBOT_SPEED_MAX * t_appear + 1e-9]  # where the robot may be then
        if np.linalg.norm(reachable - end_a, axis=1).min() < APPEAR_CLEAR_M:
            continue  # a route that comes back past the walk's end (zigzag): the robot may be there
        t_due = s / ROBOT_SPEED_ESTIMATE  # [s] when the robot should be at the crossing
        approach = float(np.linalg.norm(end_a - centre))  # [m] walk to the route
        low, high = PEDESTRIAN_SPEEDS
        speed = min(max(approach / max(t_due - t_appear, 1e-6), low), high)
        return DynamicObstacle(
            name="pedestrian",
            shape="cylinder",
            radius=PEDESTRIAN_RADIUS_M,
            height=PEDESTRIAN_HEIGHT_M,
            waypoints=[(float(end_a[0]), float(end_a[1])), (float(end_b[0]), float(end_b[1]))],
            speed=speed,
            t_appear=t_appear,
            repeat="stop",
        )
    return None


def plant_task(world: World, task: Task, profile: PlantProfile) -> Task:
    """``task`` as the plant runs it: with the crossing pedestrian when the profile has one and it fits."""
    pedestrian = crossing_pedestrian(world, task) if profile.pedestrian else None
    return task if pedestrian is None else task.model_copy(update={"dynamic": [*task.dynamic, pedestrian]})
