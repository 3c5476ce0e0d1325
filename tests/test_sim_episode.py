"""Episode tracker (services.sim.episode): goal sequence, termination, metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.episode import EpisodeError, EpisodeTracker, clutter_metric, scan_min_distance
from services.sim.physics import RobotState
from shared.footprint import Footprint
from shared.worlds import Task

TASK = Task(name="t", kind="straight", start=(0.0, 0.0, 0.0), goals=[(4.0, 0.0), (4.0, 3.0)], time_budget_s=30.0)


def _state(t: float, x: float, y: float, yaw: float = 0.0) -> RobotState:
    return RobotState(t, x, y, yaw, 0.0, 0.0, 0.0)


def _drive(tracker: EpisodeTracker, points: list[tuple[float, float]], dt: float = 1.0, **kw: object) -> None:
    for k, (x, y) in enumerate(points):
        if tracker.update(k * dt, _state(k * dt, x, y), (0.5, 0.0, 0.1 * k), False, **kw):  # type: ignore[arg-type]
            break


def test_success_follows_goals_in_order() -> None:
    tracker = EpisodeTracker(TASK)
    path = [(0.0, 0.0), (2.0, 0.0), (3.6, 0.0), (4.0, 1.5), (4.0, 2.6), (4.0, 5.0)]
    _drive(tracker, path, scan_min=0.8)
    out = tracker.outcome()
    assert out.success and not out.collision and not out.timed_out and out.done_reason == "success"
    assert out.goals_reached == out.n_goals == 2
    assert out.time_to_goal_s == 4.0 and out.elapsed_s == 4.0  # the last tick was ignored
    assert out.path_length_m == pytest.approx(2.0 + 1.6 + math.hypot(0.4, 1.5) + 1.1)
    assert out.d0 == pytest.approx(7.0) and out.d_remaining == 0.0
    assert out.commands.shape == (5, 3) and out.trajectory.shape == (5, 4)
    assert np.allclose(out.trajectory[:, 0], [0, 1, 2, 3, 4])
    assert np.allclose(out.scan_min_distances, 0.8)


def test_goal_order_matters_and_timeout_reports_remaining() -> None:
    tracker = EpisodeTracker(TASK)
    # visiting the second goal first does not count; the budget runs out at 31 s
    _drive(tracker, [(0.0, 0.0), (4.0, 3.0), *[(3.0, 0.0)] * 40])
    out = tracker.outcome()
    assert out.timed_out and not out.success and out.goals_reached == 0 and out.time_to_goal_s is None
    assert out.elapsed_s == 31.0
    assert out.d_remaining == pytest.approx(1.0 + 3.0)


def test_collision_ends_the_episode() -> None:
    tracker = EpisodeTracker(TASK)
    tracker.update(0.0, _state(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False, None)
    tracker.update(0.5, _state(0.5, 3.8, 0.0), (0.5, 0.0, 0.0), True, 0.0)
    out = tracker.outcome()
    assert out.collision and not out.success and out.done_reason == "collision"
    assert out.goals_reached == 0 and out.d_remaining == pytest.approx(0.2 + 3.0)
    assert len(out.scan_min_distances) == 1
    assert tracker.update(1.0, _state(1.0, 4.0, 3.0), (0.0, 0.0, 0.0), False)  # ignored, still done
    assert tracker.outcome().collision


def test_bad_ticks_are_rejected() -> None:
    tracker = EpisodeTracker(TASK)
    tracker.update(1.0, _state(1.0, 0.0, 0.0), (0.0, 0.0, 0.0), False)
    with pytest.raises(EpisodeError, match="backwards"):
        tracker.update(0.5, _state(0.5, 0.0, 0.0), (0.0, 0.0, 0.0), False)
    with pytest.raises(EpisodeError, match="finite"):
        tracker.update(2.0, _state(2.0, math.nan, 0.0), (0.0, 0.0, 0.0), False)
    with pytest.raises(EpisodeError, match="scan_min"):
        tracker.update(2.0, _state(2.0, 0.0, 0.0), (0.0, 0.0, 0.0), False, math.nan)


def test_scan_min_distance_matches_dense_boundary_sampling() -> None:
    rng = np.random.default_rng(5)
    state = _state(0.0, 1.0, -2.0, 0.7)
    points = np.c_[rng.uniform(-2, 4, (300, 2)) + [0.0, -3.0], rng.uniform(0.06, 1.4, 300)]
    # brute force: distance to a densely sampled footprint rectangle (0.70 x 0.31)
    u = np.linspace(-1, 1, 2001)
    edges = np.vstack(
        [np.c_[u * 0.35, np.full_like(u, s * 0.155)] for s in (-1, 1)]
        + [np.c_[np.full_like(u, s * 0.35), u * 0.155] for s in (-1, 1)]
    )
    c, s = math.cos(0.7), math.sin(0.7)
    world_edges = edges @ np.array([[c, s], [-s, c]]) + [1.0, -2.0]
    brute = np.min(np.linalg.norm(points[:, None, :2] - world_edges[None], axis=2))
    assert scan_min_distance(points, state, Footprint()) == pytest.approx(brute, abs=2e-3)
    low_and_high = np.array([[1.5, -2.0, 0.01], [1.5, -2.0, 3.0]])
    assert scan_min_distance(low_and_high, state, Footprint()) == math.inf
    assert scan_min_distance(np.array([[1.0, -2.0, 0.3]]), state, Footprint()) == 0.0


def test_clutter_metric_is_barns_clipped_time_ratio() -> None:
    # T_opt = 10 m / 1 m/s = 10 s: at or under 2 T_opt the score is 0.5, at or over 8 T_opt 0.125
    assert clutter_metric(True, 15.0, 10.0, 1.0) == pytest.approx(0.5)
    assert clutter_metric(True, 40.0, 10.0, 1.0) == pytest.approx(0.25)
    assert clutter_metric(True, 200.0, 10.0, 1.0) == pytest.approx(0.125)
    assert clutter_metric(True, 40.0, 10.0, 0.5) == pytest.approx(0.5)  # T_opt 20 s
    assert clutter_metric(False, 15.0, 10.0, 1.0) == 0.0
    assert clutter_metric(True, None, 10.0, 1.0) == 0.0
