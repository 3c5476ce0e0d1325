"""Episode bookkeeping: goal sequence, termination and the raw metrics of the tuner's score.

:class:`EpisodeTracker` is fed one tick at a time (sim time, ground-truth state, the command sent,
whether the robot collided, the scan's minimum obstacle distance). It advances through the goals
in order (goal i counts as reached within ``task.tolerance_m``; several may be passed in one
tick), and ends the episode on the first of: all goals reached (success), a collision, or the
elapsed time exceeding ``task.time_budget_s``. Later ticks are ignored. :meth:`outcome` returns
an :class:`EpisodeOutcome` with what eqs. 16-19 of the paper need (computed by the tuner).

:func:`scan_min_distance` gives the per-scan obstacle distance the paper's danger/warning
fractions are built on: the horizontal distance from the robot's footprint rectangle to the
nearest LiDAR return between the ground filter height and the height cap. :func:`clutter_metric`
is the clutter benchmark's score of a run against its proven route.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.sim.physics import RobotState
from shared.footprint import Footprint
from shared.worlds import Task, polyline_length

GROUND_Z_M = 0.05  # [m] returns at or below are ground (GridParams.ground_z_m default)
MAX_Z_M = 1.5  # [m] returns above are ignored (GridParams.max_z_m default)


class EpisodeError(ValueError):
    """A tick that cannot be recorded (time going backwards, non-finite values)."""


@dataclass(frozen=True)
class EpisodeOutcome:
    """Result of one episode; lengths in m, times in s."""

    task: str
    success: bool  # every goal reached, no collision, within the budget
    collision: bool
    timed_out: bool
    goals_reached: int
    n_goals: int
    time_to_goal_s: float | None  # elapsed time at the last goal; None unless success
    path_length_m: float  # travelled arc length
    elapsed_s: float
    d0: float  # polyline start -> g1 -> g2 -> ...
    d_remaining: float  # final position -> current goal, plus the rest of the polyline; 0 on success
    commands: np.ndarray  # (K, 3) commanded vx, vy, omega per tick
    scan_min_distances: np.ndarray  # (S,) per-scan minimum obstacle distance; inf: nothing seen
    trajectory: np.ndarray  # (T, 4) t, x, y, yaw per tick

    @property
    def done_reason(self) -> str:
        """'success', 'collision', 'timeout' or 'running' (outcome taken before the end)."""
        if self.success:
            return "success"
        if self.collision:
            return "collision"
        return "timeout" if self.timed_out else "running"


def scan_min_distance(
    points: np.ndarray,
    state: RobotState,
    footprint: Footprint,
    ground_z: float = GROUND_Z_M,
    max_z: float = MAX_Z_M,
) -> float:
    """Horizontal distance [m] from the robot footprint to the nearest return in (ground_z, max_z].

    ``points`` are world-frame (M, 3). Returns inf when no return is in the height band; 0 for a
    return inside the footprint.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    pts = pts[(pts[:, 2] > ground_z) & (pts[:, 2] <= max_z)]
    return max(footprint.clearance((state.x, state.y, state.yaw), pts[:, :2]), 0.0)


def clutter_metric(success: bool, time_s: float | None, route_m: float, v_max: float) -> float:
    """success * T_opt / clip(T, 2 T_opt, 8 T_opt), T_opt = route_m / v_max (BARN's score; at most 0.5)."""
    if not success or time_s is None:
        return 0.0
    t_opt = route_m / v_max
    return float(t_opt / min(max(time_s, 2.0 * t_opt), 8.0 * t_opt))


class EpisodeTracker:
    """Follows one task's goal sequence tick by tick (see the module docstring)."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self._goals = np.asarray(task.goals, dtype=float)
        self.goal_index = 0
        self.done = False
        self._success = self._collision = self._timed_out = False
        self._t0: float | None = None
        self._t_last = 0.0
        self._t_success: float | None = None
        self._path = 0.0
        self._last_xy: tuple[float, float] | None = None
        self._commands: list[tuple[float, float, float]] = []
        self._scans: list[float] = []
        self._trajectory: list[tuple[float, float, float, float]] = []

    @property
    def current_goal(self) -> tuple[float, float] | None:
        """The goal being driven to, None once all are reached."""
        if self.goal_index >= len(self._goals):
            return None
        g = self._goals[self.goal_index]
        return (float(g[0]), float(g[1]))

    def update(
        self,
        t: float,
        state: RobotState,
        cmd: tuple[float, float, float],
        collided: bool,
        scan_min: float | None = None,
    ) -> bool:
        """Record one tick; returns True once the episode has ended."""
        if self.done:
            return True
        values = (t, state.x, state.y, state.yaw, *cmd)
        if len(cmd) != 3 or not all(math.isfinite(float(v)) for v in values):
            raise EpisodeError(f"tick at t={t!r}: time, state and command must be finite")
        if scan_min is not None and (math.isnan(scan_min) or scan_min < 0.0):
            raise EpisodeError(f"tick at t={t!r}: scan_min must be >= 0 or inf, got {scan_min!r}")
        if self._t0 is None:
            self._t0 = float(t)
        elif t < self._t_last:
            raise EpisodeError(f"time went backwards: {t} after {self._t_last}")
        self._t_last = float(t)
        if self._last_xy is not None:
            self._path += math.hypot(state.x - self._last_xy[0], state.y - self._last_xy[1])
        self._last_xy = (state.x, state.y)
        self._commands.append((float(cmd[0]), float(cmd[1]), float(cmd[2])))
        if scan_min is not None:
            self._scans.append(float(scan_min))
        self._trajectory.append((float(t), state.x, state.y, state.yaw))

        elapsed = self.elapsed_s
        if collided:
            self._collision = self.done = True
            return True
        while self.current_goal is not None:
            gx, gy = self.current_goal
            if math.hypot(state.x - gx, state.y - gy) > self.task.tolerance_m:
                break
            self.goal_index += 1
        if self.current_goal is None and elapsed <= self.task.time_budget_s:
            self._success = self.done = True
            self._t_success = elapsed
        elif elapsed > self.task.time_budget_s:
            self._timed_out = self.done = True
        return self.done

    @property
    def elapsed_s(self) -> float:
        return 0.0 if self._t0 is None else self._t_last - self._t0

    def _remaining(self) -> float:
        if self.current_goal is None or self._last_xy is None:
            return 0.0 if self.current_goal is None else polyline_length([self.task.start[:2], *self.task.goals])
        rest = self._goals[self.goal_index :]
        return polyline_length([self._last_xy, *rest])

    def outcome(self) -> EpisodeOutcome:
        """The episode so far (final once ``done``)."""
        return EpisodeOutcome(
            task=self.task.name,
            success=self._success,
            collision=self._collision,
            timed_out=self._timed_out,
            goals_reached=self.goal_index,
            n_goals=len(self._goals),
            time_to_goal_s=self._t_success,
            path_length_m=self._path,
            elapsed_s=self.elapsed_s,
            d0=self.task.d0,
            d_remaining=self._remaining(),
            commands=np.asarray(self._commands, dtype=float).reshape(-1, 3),
            scan_min_distances=np.asarray(self._scans, dtype=float),
            trajectory=np.asarray(self._trajectory, dtype=float).reshape(-1, 4),
        )
