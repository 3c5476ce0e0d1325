"""Recovery behaviours: no progress for a while -> back up along the driven path, turn to the
freest heading, wait, re-plan; each recovery counted once."""

from __future__ import annotations

import math

import numpy as np

from services.mapper.grid import build_grid
from services.planner.recovery import Recovery, freest_heading
from shared.geometry import wrap_angle
from shared.params import GridParams, PlannerParams

PLANNER = PlannerParams()
GRID = GridParams()


def walls(*segments: tuple[float, float, float, float], spacing: float = 0.03) -> np.ndarray:
    points = []
    for x0, y0, x1, y1 in segments:
        n = max(2, math.ceil(math.hypot(x1 - x0, y1 - y0) / spacing))
        t = np.linspace(0.0, 1.0, n)
        points.append(np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0)]))
    return np.vstack(points)


def test_freest_heading_matches_a_brute_force_ray_march() -> None:
    # A U of walls open to the south-west: the longest free ray leaves through the opening.
    grid = build_grid(walls((1.0, -1.0, 1.0, 2.0), (-2.0, 1.0, 1.0, 1.0)), (0.0, 0.0), GRID)
    heading = freest_heading(grid, (0.0, 0.0), (3.0, 0.0))
    best, best_length = None, -1.0
    for candidate in np.linspace(-math.pi, math.pi, 24, endpoint=False):
        length = 0.0
        for s in np.arange(0.125, 10.0, 0.125):
            x, y = s * math.cos(candidate), s * math.sin(candidate)
            if not grid.contains((x, y)):
                break
            ix, iy = grid.world_to_cell((x, y))
            if grid.blocked[iy, ix] and s > grid.resolution:
                break
            length = s
        if length > best_length + 1e-9:
            best, best_length = candidate, length
    assert best is not None and abs(wrap_angle(heading - best)) < 1e-9
    assert math.cos(heading) < 0.0 or math.sin(heading) < 0.0  # not into the U


def test_no_progress_runs_back_up_turn_wait_then_replans() -> None:
    grid = build_grid(walls((2.0, -3.0, 2.0, 3.0)), (1.0, 0.0), GRID)  # a wall ahead
    recovery = Recovery(PLANNER)
    goal = (5.0, 0.0)
    t, dt = 0.0, 0.1
    for k in range(11):  # drove 1 m east...
        assert recovery.update(t, (0.1 * k, 0.0, 0.0), grid, goal) is None
        t += dt
    pose = (1.0, 0.0, 0.0)
    action = None
    while action is None and t < 1.1 + PLANNER.recovery_after_s + 0.5:  # ...then stood still
        action = recovery.update(t, pose, grid, goal)
        t += dt
    assert action is not None and recovery.count == 1
    assert t >= PLANNER.recovery_after_s + 0.5  # a full window of standing (within the progress radius)
    assert action.phase == "backup" and action.reverse
    assert action.path is not None
    np.testing.assert_allclose(action.path[0], pose[:2])
    assert action.path[-1][0] < pose[0] - 0.3 and np.allclose(action.path[:, 1], 0.0)  # back along the trace
    # Reach the back-up end: the turn starts, towards the freest heading.
    pose = (float(action.path[-1][0]), 0.0, 0.0)
    action = recovery.update(t, pose, grid, goal)
    assert action is not None and action.phase == "turn" and not action.reverse
    heading = freest_heading(grid, pose[:2], goal)
    assert action.path is not None
    direction = action.path[-1] - action.path[0]
    assert abs(wrap_angle(math.atan2(direction[1], direction[0]) - heading)) < 1e-9
    # Facing it: wait with no path for recovery_wait_s, then normal planning again.
    t += dt
    pose = (pose[0], pose[1], heading)
    action = recovery.update(t, pose, grid, goal)
    assert action is not None and action.phase == "wait" and action.path is None
    t += PLANNER.recovery_wait_s + dt
    assert recovery.update(t, pose, grid, goal) is None and not recovery.active
    # A fresh window: standing still a little longer does not recover at once, and it is counted once.
    assert recovery.update(t + 1.0, pose, grid, goal) is None and recovery.count == 1


def test_a_robot_that_moves_never_recovers() -> None:
    grid = build_grid(np.zeros((0, 2)), (0.0, 0.0), GRID)
    recovery = Recovery(PLANNER)
    for k in range(200):
        x = 0.2 * math.sin(0.05 * k) + 0.02 * k  # slow, but getting somewhere
        assert recovery.update(0.1 * k, (x, 0.0, 0.0), grid, (30.0, 0.0)) is None
    assert recovery.count == 0


def test_phases_end_on_their_time_even_when_the_robot_cannot_move() -> None:
    grid = build_grid(np.zeros((0, 2)), (0.0, 0.0), GRID)
    recovery = Recovery(PLANNER)
    t = 0.0
    phases = []
    while t < 2 * PLANNER.recovery_after_s + 2 * PLANNER.recovery_phase_s + PLANNER.recovery_wait_s:
        action = recovery.update(t, (0.0, 0.0, math.pi), grid, (5.0, 0.0))  # stuck, facing away
        phases.append(action.phase if action else None)
        t += 0.1
    assert "turn" in phases and "wait" in phases
    assert "backup" not in phases  # it never drove: no path to back up along
    assert phases[-1] is None or recovery.count >= 1
