"""Plant profiles: which robot, sensor and extra traffic the sim simulates, by name.

The paper's phase 3 ran the tuned and the hand-tuned weights on the real Go2 in a laboratory room
with moving people (E4). Our proxy for it is the ``perturbed`` plant: the same worlds, but a robot
that responds more slowly than the MPC's model assumes (first-order lag tau_v 0.25 s and tau_w
0.20 s against the model's 0.12 s and 0.10 s), odometry with white velocity noise, a per-episode
speed scale error and yaw-rate drift, a LiDAR that loses 10% of its returns and measures with
twice the range noise, and a pedestrian who walks across the robot's route
(:func:`crossing_pedestrian`). ``nominal`` is the sim's default robot and sensor.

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
from services.sim.world import DynamicObstacle, Task, World

PEDESTRIAN_RADIUS_M = 0.25  # [m] a person seen from above
PEDESTRIAN_HEIGHT_M = 1.75  # [m]
PEDESTRIAN_SPEED = 0.8  # [m/s] a slow walk
ROBOT_SPEED_ESTIMATE = 0.5  # [m/s] to time the crossing: a bit under the MPC's 0.6 m/s cruise
CROSSING_MAX_M = 2.5  # [m] the pedestrian walks at most this far either side of the route
CROSSING_MIN_M = 0.5  # [m] shortest walk across the route (a narrow aisle)
CROSSING_GOOD_M = 2.0  # [m] a walk this long ends the search for a crossing point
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
    description: str
    robot: RobotConfig
    lidar: LidarConfig
    pedestrian: bool


PLANTS: dict[str, PlantProfile] = {
    "nominal": PlantProfile("nominal", "the sim's default robot and LiDAR", RobotConfig(), LidarConfig(), False),
    "perturbed": PlantProfile(
        "perturbed",
        "actuation lag tau_v 0.25 s / tau_w 0.20 s, odometry velocity noise 0.02, scale error 2%, "
        "yaw drift 0.002 rad/s (sigmas), LiDAR dropout 10% and range noise 0.02 m, a pedestrian crossing the route",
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


def _pacing_start(a: np.ndarray, b: np.ndarray, s0: float) -> list[tuple[float, float]]:
    """Loop waypoints of a walk back and forth between ``a`` and ``b`` that starts ``s0`` metres
    into the cycle a -> b -> a (so the walk can begin anywhere, in either direction)."""
    span = float(np.linalg.norm(b - a))
    if s0 <= span:
        here, ahead, behind = a + (b - a) * (s0 / span), b, a
    else:
        here, ahead, behind = b + (a - b) * ((s0 - span) / span), a, b
    points = [here, ahead, behind]  # here may coincide with an end: a zero-length leg, harmless
    return [(float(p[0]), float(p[1])) for p in points]


def _segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance [m] from ``point`` to the segment a-b."""
    ab = b - a
    t = float(np.clip(np.dot(point - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(point - (a + t * ab)))


def crossing_pedestrian(world: World, task: Task, route: Route | None = None) -> DynamicObstacle | None:
    """A pedestrian who walks back and forth across the robot's route, timed to meet the robot.

    The route is the task's A* reference route on the known map (:mod:`services.sim.route`), so
    the pedestrian stands where the robot will really pass. It walks the normal of the route at
    a crossing point, as far as the walls and the world's bounds allow (at most CROSSING_MAX_M
    either side). The crossing point is the middle of the route, or the fraction of it nearest
    the middle (in steps of 5%) that is at least GOAL_CLEAR_M from every goal, whose walk stays
    START_CLEAR_M from the start and is at least CROSSING_GOOD_M long; where no point allows
    that, the one with the longest walk (at least CROSSING_MIN_M). A route that runs only through
    aisles too narrow to pass a person in (the serpentine of E3) gets no pedestrian: None. It walks
    from the start of the episode
    (so it never pops up next to the robot), in the phase that brings it onto the route when a
    robot at ROBOT_SPEED_ESTIMATE gets there.
    """
    route = route or reference_route(world, task)
    need = PEDESTRIAN_RADIUS_M + WALL_MARGIN_M
    start = np.asarray(task.start[:2], dtype=float)
    goals = np.asarray(task.goals, dtype=float)
    candidates: list[tuple[float, float, np.ndarray, np.ndarray]] = []  # (s, walk, end a, end b)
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
            if left + right >= CROSSING_GOOD_M:
                break
    if candidates:
        s, walk, end_a, end_b = max(candidates, key=lambda c: min(c[1], CROSSING_GOOD_M))  # first of the best
        t_cross = s / ROBOT_SPEED_ESTIMATE  # [s]
        right = float(np.linalg.norm(route.at(s)[0] - end_a))
        s0 = (right - PEDESTRIAN_SPEED * t_cross) % (2.0 * walk)  # on the route (s = right) at t_cross
        return DynamicObstacle(
            name="pedestrian",
            shape="cylinder",
            radius=PEDESTRIAN_RADIUS_M,
            height=PEDESTRIAN_HEIGHT_M,
            waypoints=_pacing_start(end_a, end_b, s0),
            speed=PEDESTRIAN_SPEED,
            repeat="loop",
        )
    return None


def plant_task(world: World, task: Task, profile: PlantProfile) -> Task:
    """``task`` as the plant runs it: with the crossing pedestrian when the profile has one and it fits."""
    pedestrian = crossing_pedestrian(world, task) if profile.pedestrian else None
    return task if pedestrian is None else task.model_copy(update={"dynamic": [*task.dynamic, pedestrian]})
