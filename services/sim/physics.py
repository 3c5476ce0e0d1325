"""Kinematic simulator of a Go2-sized holonomic base in pybullet (DIRECT mode, no dynamics).

Each step turns the body-frame command (vx, vy, omega) into the base velocity through a
saturation, an optional first-order lag (tau_v, tau_w; the 6-state model of the reference MPC)
and acceleration limits, then integrates the pose exactly on SE(2) (constant twist over the
step), in sub-steps of at most ``max_substep_m`` / ``max_substep_rad`` so the robot cannot jump
through a thin wall. The robot body is the bare rectangle of the stack's footprint
(:class:`shared.footprint.Footprint`, the params file's ``[robot]`` section; its margin is the
stack's, not the body's), ``height_m`` tall. After each sub-step the box is placed with
``resetBasePositionAndOrientation`` and measured with ``getClosestPoints`` against the obstacles
near it; touching or penetrating one is a collision: the robot stays at the last free pose with
zero velocity and ``step`` returns True. The least distance measured since ``reset`` is
``min_clearance`` (the episode's ``min_clearance_m``, exact primitive geometry, capped at
``CONTACT_REACH_M``).

Each Simulator holds a pybullet contact client of its own (so several Simulators can live in one
process) with the static solids as exact primitive bodies, the dynamic obstacles and the robot
box, for the contact and clearance queries. The LiDAR casts with the engine its config names
(:mod:`services.sim.lidar`): an Embree scene of the static solids merged into one triangle mesh,
the dynamic obstacles cast analytically where they stand; or a second pybullet client holding
that mesh plus the dynamic obstacles as bodies. All randomness (odometry errors, LiDAR noise and dropout,
pattern rotation) comes from ``np.random.default_rng([seed, episode])``, or from
``[reset seed, crc32(task name)]`` when ``reset`` is given a seed (an episode that replays exactly).
"""

from __future__ import annotations

import contextlib
import math
import zlib
from dataclasses import dataclass, replace
from types import TracebackType

import numpy as np
import pybullet as p
from pydantic import BaseModel, ConfigDict, Field

from services.sim.lidar import Lidar, LidarConfig, add_merged_mesh, primitive_body
from services.sim.raycast import EmbreeRays, PybulletRays
from shared.footprint import Footprint
from shared.geometry import wrap_angle
from shared.worlds import DynamicObstacle, Task, World

PARKED_Z = -1000.0  # [m] where a dynamic obstacle waits before it appears
CONTACT_REACH_M = 1.0  # [m] solids farther than this from the body are not measured (min_clearance cap)


class SimError(RuntimeError):
    """Misuse of the simulator (stepping before reset, a non-finite command, a closed client)."""


class RobotConfig(BaseModel):
    """Motion response and odometry errors of the simulated robot (its footprint: the params' ``[robot]``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    height_m: float = Field(0.40, gt=0.0, description="body box height from the ground [m]")
    vx_max: float = Field(1.5, gt=0.0, description="|vx| saturation [m/s]")
    vy_max: float = Field(1.0, gt=0.0, description="|vy| saturation [m/s]")
    omega_max: float = Field(2.5, gt=0.0, description="|omega| saturation [rad/s]")
    accel_max: float = Field(2.0, gt=0.0, description="per-axis linear acceleration limit [m/s^2]")
    alpha_max: float = Field(4.0, gt=0.0, description="yaw acceleration limit [rad/s^2]")
    tau_v_s: float = Field(0.12, ge=0.0, description="first-order lag of vx, vy (0: none) [s]")
    tau_w_s: float = Field(0.10, ge=0.0, description="first-order lag of omega (0: none) [s]")
    max_substep_m: float = Field(0.05, gt=0.0, description="longest translation per collision check [m]")
    max_substep_rad: float = Field(0.05, gt=0.0, description="largest rotation per collision check [rad]")
    clearance_cap_m: float = Field(3.0, gt=0.0, description="clearance() never reports more [m]")
    odom_velocity_noise: float = Field(0.0, ge=0.0, description="white noise on measured vx, vy [m/s], omega [rad/s]")
    odom_scale_error: float = Field(0.0, ge=0.0, description="sigma of a per-episode speed scale error [-]")
    odom_yaw_drift: float = Field(0.0, ge=0.0, description="sigma of a per-episode yaw-rate bias [rad/s]")

    @property
    def noisy_odometry(self) -> bool:
        return self.odom_velocity_noise > 0 or self.odom_scale_error > 0 or self.odom_yaw_drift > 0


@dataclass(frozen=True)
class RobotState:
    """Pose in the world frame and velocity in the body frame at sim time ``t``."""

    t: float  # [s]
    x: float  # [m]
    y: float  # [m]
    yaw: float  # [rad], wrapped to (-pi, pi]
    vx: float  # [m/s]
    vy: float  # [m/s]
    omega: float  # [rad/s]


def se2_integrate(
    x: float, y: float, yaw: float, vx: float, vy: float, omega: float, dt: float
) -> tuple[float, float, float]:
    """Exact pose after ``dt`` at a constant body twist (vx, vy, omega)."""
    th = omega * dt
    if abs(th) < 1e-9:
        a, b = 1.0 - th * th / 6.0, th / 2.0  # sin(th)/th, (1 - cos th)/th to second order
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th
    dxb, dyb = (a * vx - b * vy) * dt, (b * vx + a * vy) * dt
    c, s = math.cos(yaw), math.sin(yaw)
    return x + c * dxb - s * dyb, y + s * dxb + c * dyb, wrap_angle(yaw + th)


def _quat_yaw(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)]


class Simulator:
    """One world in two pybullet clients of its own (contact and rays); see the module docstring."""

    def __init__(
        self,
        world: World,
        robot: RobotConfig | None = None,
        lidar: LidarConfig | None = None,
        seed: int = 0,
        footprint: Footprint | None = None,
    ) -> None:
        self.world = world
        self.robot = robot or RobotConfig()
        self.footprint = footprint or Footprint()
        self.lidar_config = lidar or LidarConfig()
        self.seed = int(seed)
        self.client = p.connect(p.DIRECT)  # contact client
        self._episode = 0
        self._rng = np.random.default_rng([self.seed, self._episode])
        solids = world.solids()
        self._embree: EmbreeRays | None = None
        self.ray_client = -1  # the pybullet engine's client
        if self.lidar_config.engine == "embree":
            self._embree = EmbreeRays(solids)
            self._lidar = Lidar(self.lidar_config, self._embree, self._rng)
            self.mesh_triangles = len(self._embree.triangles)
        else:
            self.ray_client = p.connect(p.DIRECT)
            self._lidar = Lidar(self.lidar_config, PybulletRays(self.ray_client), self._rng)
            self.mesh_triangles = add_merged_mesh(self.ray_client, solids)
        self._static_bodies = [primitive_body(self.client, s) for s in solids]
        self._static_aabbs = np.array([s.aabb() for s in solids]).reshape(-1, 6)
        half = [self.footprint.half_length_m, self.footprint.half_width_m, self.robot.height_m / 2]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        self._robot_body = p.createMultiBody(0, shape, physicsClientId=self.client)
        self._dynamic: list[tuple[DynamicObstacle, int, int]] = []  # (obstacle, contact body, ray body)
        self._task: Task | None = None
        self._state = RobotState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._odom = self._state
        self._odom_scale = 1.0
        self._odom_bias = 0.0
        self._robot_xy = (0.0, 0.0)
        self.min_clearance = CONTACT_REACH_M
        self._dynamic_t = 0.0  # when the dynamic obstacles were last placed [s]
        self._place_robot(0.0, 0.0, 0.0)

    # --- episode ----------------------------------------------------------------------------

    def reset(self, task: Task, seed: int | None = None) -> RobotState:
        """Start an episode of ``task``: robot at its start at rest, t = 0, its dynamic obstacles."""
        self._check_open()
        for _, contact_body, ray_body in self._dynamic:
            p.removeBody(contact_body, physicsClientId=self.client)
            if ray_body >= 0:
                p.removeBody(ray_body, physicsClientId=self.ray_client)
        self._dynamic = []
        for obstacle in (*self.world.dynamic, *task.dynamic):
            solid = obstacle.solid_at(obstacle.waypoints[0])
            ray_body = primitive_body(self.ray_client, solid) if self.ray_client >= 0 else -1
            self._dynamic.append((obstacle, primitive_body(self.client, solid), ray_body))
        # Seeded by (seed, task) when a seed is given: the same episode replays exactly, whatever ran before.
        stream = [self.seed, self._episode] if seed is None else [int(seed), zlib.crc32(task.name.encode())]
        self._rng = np.random.default_rng(stream)
        self._episode += 1
        self._lidar.rng = self._rng
        cfg = self.robot
        self._odom_scale = 1.0 + (self._rng.normal(0.0, cfg.odom_scale_error) if cfg.odom_scale_error else 0.0)
        self._odom_bias = self._rng.normal(0.0, cfg.odom_yaw_drift) if cfg.odom_yaw_drift else 0.0
        x, y, yaw = task.start
        self._task = task
        self._state = RobotState(0.0, float(x), float(y), wrap_angle(float(yaw)), 0.0, 0.0, 0.0)
        self._odom = self._state
        self._place_robot(self._state.x, self._state.y, self._state.yaw)
        self._move_dynamic(0.0)
        self.min_clearance = CONTACT_REACH_M
        self._contact_distance()
        return self._state

    @property
    def state(self) -> RobotState:
        """Ground truth."""
        return self._state

    @property
    def time(self) -> float:
        return self._state.t

    def odometry(self) -> RobotState:
        """Odometry estimate: ground truth unless RobotConfig sets odometry errors.

        The estimate starts at the true start pose and integrates the measured body velocity
        (true velocity times a per-episode scale error, plus white noise and a yaw-rate bias).
        """
        return self._odom if self.robot.noisy_odometry else self._state

    def step(self, cmd: tuple[float, float, float], dt: float) -> bool:
        """Advance ``dt`` seconds under body command (vx, vy, omega); True when the robot collided."""
        self._check_open()
        if self._task is None:
            raise SimError("call reset(task) before step()")
        if len(cmd) != 3 or not all(math.isfinite(float(c)) for c in cmd):
            raise SimError(f"command must be three finite numbers (vx, vy, omega), got {cmd!r}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise SimError(f"dt must be a positive number of seconds, got {dt!r}")
        s, cfg = self._state, self.robot
        vx, vy, omega = self._respond((s.vx, s.vy, s.omega), tuple(float(c) for c in cmd), dt)
        n = max(1, math.ceil(max(math.hypot(vx, vy) * dt / cfg.max_substep_m, abs(omega) * dt / cfg.max_substep_rad)))
        h = dt / n
        x, y, yaw = s.x, s.y, s.yaw
        for k in range(1, n + 1):
            nx, ny, nyaw = se2_integrate(x, y, yaw, vx, vy, omega, h)
            self._move_dynamic(s.t + k * h)
            self._place_robot(nx, ny, nyaw)
            if self._contact_distance() <= 0.0:
                # stay at the last free pose for the rest of the step; the clock still advances dt
                self._move_dynamic(s.t + dt)
                self._place_robot(x, y, yaw)
                self._state = RobotState(s.t + dt, x, y, yaw, 0.0, 0.0, 0.0)
                self._advance_odometry(vx, vy, omega, (k - 1) * h, self._state)
                return True
            x, y, yaw = nx, ny, nyaw
        self._state = RobotState(s.t + dt, x, y, yaw, vx, vy, omega)
        self._advance_odometry(vx, vy, omega, dt, self._state)
        return False

    def _respond(self, v: tuple[float, float, float], cmd: tuple[float, ...], dt: float) -> tuple[float, float, float]:
        """Velocity after ``dt``: saturation, first-order lag, then acceleration limits."""
        cfg = self.robot
        limits = (cfg.vx_max, cfg.vy_max, cfg.omega_max)
        taus = (cfg.tau_v_s, cfg.tau_v_s, cfg.tau_w_s)
        accels = (cfg.accel_max, cfg.accel_max, cfg.alpha_max)
        out = []
        for v0, c, vmax, tau, amax in zip(v, cmd, limits, taus, accels, strict=True):
            target = min(max(c, -vmax), vmax)
            desired = target if tau == 0.0 else v0 + (target - v0) * (1.0 - math.exp(-dt / tau))
            out.append(v0 + min(max(desired - v0, -amax * dt), amax * dt))
        return out[0], out[1], out[2]

    def _advance_odometry(self, vx: float, vy: float, omega: float, dt: float, truth: RobotState) -> None:
        if not self.robot.noisy_odometry:
            return
        sigma = self.robot.odom_velocity_noise
        noise = self._rng.normal(0.0, sigma, 3) if sigma > 0 else np.zeros(3)
        mx, my = vx * self._odom_scale + noise[0], vy * self._odom_scale + noise[1]
        mw = omega * self._odom_scale + self._odom_bias + noise[2]
        o = self._odom
        x, y, yaw = se2_integrate(o.x, o.y, o.yaw, mx, my, mw, dt) if dt > 0 else (o.x, o.y, o.yaw)
        self._odom = RobotState(truth.t, x, y, yaw, mx, my, mw)

    # --- geometry queries -------------------------------------------------------------------

    def _place_robot(self, x: float, y: float, yaw: float) -> None:
        p.resetBasePositionAndOrientation(
            self._robot_body, [x, y, self.robot.height_m / 2.0], _quat_yaw(yaw), physicsClientId=self.client
        )
        self._robot_xy = (x, y)

    def _move_dynamic(self, t: float) -> None:
        self._dynamic_t = t
        for obstacle, contact_body, ray_body in self._dynamic:
            pos = obstacle.position(t)
            where = [pos[0], pos[1], obstacle.height / 2.0] if pos is not None else [0.0, 0.0, PARKED_Z]
            for client, body in ((self.client, contact_body), (self.ray_client, ray_body)):
                if body >= 0:
                    p.resetBasePositionAndOrientation(body, where, _quat_yaw(obstacle.yaw), physicsClientId=client)

    def _nearby_bodies(self, margin: float) -> list[int]:
        """Static bodies whose AABB lies within ``margin`` of the robot's circumscribed disc, plus dynamic."""
        reach = self.footprint.circumscribed_radius_m + margin
        x, y = self._robot_xy
        a = self._static_aabbs
        near = (a[:, 0] <= x + reach) & (a[:, 3] >= x - reach) & (a[:, 1] <= y + reach) & (a[:, 4] >= y - reach)
        return [self._static_bodies[i] for i in np.nonzero(near)[0]] + [b for _, b, _ in self._dynamic]

    def _contact_distance(self) -> float:
        """Least distance [m] from the body to a solid within CONTACT_REACH_M (<= 0: contact); kept in min_clearance."""
        best = CONTACT_REACH_M
        for body in self._nearby_bodies(CONTACT_REACH_M):
            for point in p.getClosestPoints(self._robot_body, body, CONTACT_REACH_M, physicsClientId=self.client):
                best = min(best, point[8])
        self.min_clearance = min(self.min_clearance, max(best, 0.0))
        return best

    def clearance(self) -> float:
        """Ground-truth distance from the robot box to the nearest obstacle [m], capped at clearance_cap_m."""
        self._check_open()
        cap = self.robot.clearance_cap_m
        best = cap
        for body in self._nearby_bodies(cap):
            points = p.getClosestPoints(self._robot_body, body, cap, physicsClientId=self.client)
            if points:
                best = min(best, min(pt[8] for pt in points))
        return max(best, 0.0)

    def scan(self, num_threads: int | None = None) -> np.ndarray:
        """One LiDAR scan at the current pose: world-frame returns (M, 3) float32.

        ``num_threads`` overrides LidarConfig.num_threads (benchmarks).
        """
        self._check_open()
        if self._task is None:
            raise SimError("call reset(task) before scan()")
        s = self._state
        self.place_ray_obstacles()
        return self._lidar.scan(s.x, s.y, s.yaw, num_threads)

    def place_ray_obstacles(self) -> None:
        """Give the Embree engine the dynamic obstacles where the contact client has them now."""
        if self._embree is not None:
            standing = [(o, o.position(self._dynamic_t)) for o, _, _ in self._dynamic]
            self._embree.dynamic = [o.solid_at(pos) for o, pos in standing if pos is not None]

    def dynamic_positions(self) -> dict[str, tuple[float, float] | None]:
        """Current ground position of each dynamic obstacle (None before it appears)."""
        return {o.name or str(k): o.position(self.time) for k, (o, _, _) in enumerate(self._dynamic)}

    def teleport(self, x: float, y: float, yaw: float) -> RobotState:
        """Place the robot at a pose at rest (tests and tools); odometry follows."""
        self._check_open()
        self._state = replace(self._state, x=x, y=y, yaw=wrap_angle(yaw), vx=0.0, vy=0.0, omega=0.0)
        self._odom = self._state
        self._place_robot(x, y, self._state.yaw)
        return self._state

    # --- lifetime ---------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self.client < 0:
            raise SimError("simulator is closed")

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self.client >= 0:
            p.disconnect(physicsClientId=self.client)
            if self.ray_client >= 0:
                p.disconnect(physicsClientId=self.ray_client)
            self.client = -1

    def __enter__(self) -> Simulator:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: pybullet may already be gone
            self.close()
