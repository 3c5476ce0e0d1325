"""Recovery behaviours of the planner: what to do when the robot makes no progress.

``Recovery.update`` is pure apart from its own state (pose history and phase), and is called at
the planner's 10 Hz with the pose and the grid. When the robot has moved less than
``recovery_progress_m`` in the last ``recovery_after_s`` seconds while it has a goal (stuck in
front of a gap it cannot take, or dithering between two plans), it runs, in order:

1. **back up** along the driven path, ``recovery_backup_m`` back, facing as it was (the path is
   published with ``reverse`` set, so the MPC's reference yaw is the tangent turned by pi);
2. **turn** to the freest heading: of 24 headings, the one whose ray on the grid runs longest
   before a hard cell (ties go to the heading nearest the goal direction), by a short path
   along it;
3. **wait** ``recovery_wait_s`` with no path (the MPC stops), so the grid sees the scene still;
4. **re-plan**: normal planning resumes with a fresh progress window.

Each phase ends when it is done or after its time (``recovery_phase_s``), so a recovery can
never hold the robot for good. Every recovery started is counted (health ``recoveries``, and
a ``RecoveryEvent`` on ``<ns>/plan/recovery``, which the sim reports in the run JSON field
``recoveries``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from shared.geometry import wrap_angle
from shared.grid import OccupancyGrid
from shared.params import PlannerParams

Phase = Literal["backup", "turn", "wait"]
HEADINGS = 24  # candidate headings of the turn phase
TURN_PATH_M = 0.4  # length of the short path that points the robot along the freest heading [m]
TURN_DONE_RAD = 0.3  # the turn is done within this of the heading [rad]
BACKUP_DONE_M = 0.15  # the back-up is done this close to its end [m]
TRACE_STEP_M = 0.1  # the driven path is remembered every this much travel [m]
TRACE_KEEP_M = 5.0  # ...for this much of it [m]


@dataclass(frozen=True)
class RecoveryAction:
    """What the planner publishes while recovering: a path (None: no path, stand still)."""

    phase: Phase
    path: NDArray[np.float64] | None  # (K, 2) world frame [m]
    reverse: bool  # drive the path backwards, facing away from it


def freest_heading(grid: OccupancyGrid, robot_xy: tuple[float, float], goal_xy: tuple[float, float]) -> float:
    """The heading [rad] whose ray from the robot runs longest over free cells (ties: nearest the goal's)."""
    goal_heading = math.atan2(goal_xy[1] - robot_xy[1], goal_xy[0] - robot_xy[0])
    x_min, y_min, x_max, y_max = grid.bounds
    step = 0.5 * grid.resolution
    best = (-1.0, math.inf, goal_heading)  # (free length, angle to the goal heading, heading)
    for heading in np.linspace(-math.pi, math.pi, HEADINGS, endpoint=False):
        direction = np.array([math.cos(heading), math.sin(heading)])
        length = 0.0
        while True:
            point = np.asarray(robot_xy) + (length + step) * direction
            if not (x_min <= point[0] < x_max and y_min <= point[1] < y_max):
                break
            ix, iy = grid.world_to_cell((float(point[0]), float(point[1])))
            if grid.blocked[iy, ix] and length + step > grid.resolution:  # the robot's own cell may be inflated
                break
            length += step
        off = abs(wrap_angle(float(heading) - goal_heading))
        if length > best[0] + 1e-9 or (abs(length - best[0]) <= 1e-9 and off < best[1]):
            best = (length, off, float(heading))
    return best[2]


class Recovery:
    """No-progress watchdog and the recovery sequence; see the module docstring."""

    def __init__(self, params: PlannerParams) -> None:
        self.params = params
        self.count = 0
        self.reset()

    def reset(self) -> None:
        """New episode or new goal: forget the history, end any recovery (the count is the caller's)."""
        self._window: deque[tuple[float, float, float]] = deque()  # (t, x, y) of the last recovery_after_s
        self._trace: deque[tuple[float, float]] = deque()  # driven path, every TRACE_STEP_M
        self._phase: Phase | None = None
        self._phase_start = 0.0
        self._target: tuple[float, float] | None = None  # back-up end, or the turn's heading as (cos, sin)
        self._heading = 0.0

    @property
    def active(self) -> bool:
        return self._phase is not None

    def _remember(self, now: float, x: float, y: float) -> None:
        self._window.append((now, x, y))
        while self._window and now - self._window[0][0] > self.params.recovery_after_s:
            self._window.popleft()
        if not self._trace or math.dist(self._trace[-1], (x, y)) >= TRACE_STEP_M:
            self._trace.append((x, y))
            while len(self._trace) > TRACE_KEEP_M / TRACE_STEP_M:
                self._trace.popleft()

    def _stuck(self, now: float) -> bool:
        if not self._window or now - self._window[0][0] < self.params.recovery_after_s - 1e-9:
            return False  # not yet a full window of history
        xy = np.array([(x, y) for _, x, y in self._window])
        return float(np.max(np.hypot(*(xy - xy[-1]).T))) < self.params.recovery_progress_m

    def _backup_path(self, x: float, y: float) -> NDArray[np.float64] | None:
        points = [(x, y)]
        travelled = 0.0
        for point in reversed(list(self._trace)[:-1]):
            travelled += math.dist(points[-1], point)
            points.append(point)
            if travelled >= self.params.recovery_backup_m:
                break
        return np.array(points) if travelled >= BACKUP_DONE_M else None

    def update(
        self, now: float, pose: tuple[float, float, float], grid: OccupancyGrid, goal_xy: tuple[float, float]
    ) -> RecoveryAction | None:
        """The recovery action for this tick, or None for normal planning."""
        x, y, yaw = pose
        if self._phase is None:
            self._remember(now, x, y)
            if not self._stuck(now):
                return None
            self.count += 1
            backup = self._backup_path(x, y)
            if backup is not None:
                self._start("backup", now)
                self._target = (float(backup[-1, 0]), float(backup[-1, 1]))
                return RecoveryAction("backup", backup, reverse=True)
            self._start_turn(now, (x, y), grid, goal_xy)
        elapsed = now - self._phase_start
        if self._phase == "backup":
            assert self._target is not None
            if math.dist((x, y), self._target) > BACKUP_DONE_M and elapsed < self.params.recovery_phase_s:
                return RecoveryAction("backup", np.array([(x, y), self._target]), reverse=True)
            self._start_turn(now, (x, y), grid, goal_xy)
            elapsed = 0.0
        if self._phase == "turn":
            if abs(wrap_angle(yaw - self._heading)) > TURN_DONE_RAD and elapsed < self.params.recovery_phase_s:
                ahead = (x + TURN_PATH_M * math.cos(self._heading), y + TURN_PATH_M * math.sin(self._heading))
                return RecoveryAction("turn", np.array([(x, y), ahead]), reverse=False)
            self._start("wait", now)
            elapsed = 0.0
        if self._phase == "wait" and elapsed < self.params.recovery_wait_s:
            return RecoveryAction("wait", None, reverse=False)
        # Done: re-plan with a fresh progress window.
        self._phase = None
        self._window.clear()
        self._window.append((now, x, y))
        return None

    def _start(self, phase: Phase, now: float) -> None:
        self._phase = phase
        self._phase_start = now

    def _start_turn(
        self, now: float, robot: tuple[float, float], grid: OccupancyGrid, goal_xy: tuple[float, float]
    ) -> None:
        self._start("turn", now)
        self._heading = freest_heading(grid, robot, goal_xy) if grid.contains(robot) else self._heading
