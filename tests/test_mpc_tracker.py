"""20 Hz tracker: feed-forward + P correction in the body frame, clamps, stale-input stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mpc.tracker import ZERO_COMMAND, command_or_stop, sample_plan, shift_plan, track
from shared.params import RobotLimits, TrackerParams

LIMITS = RobotLimits()
PARAMS = TrackerParams()


def straight_plan(v: float, yaw: float, n: int = 20, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A consistent plan: constant body velocity (v, 0, 0) along heading ``yaw`` from the origin."""
    t = np.arange(n + 1) * dt
    states = np.stack((v * t * math.cos(yaw), v * t * math.sin(yaw), np.full(n + 1, yaw)), axis=1)
    return states, np.tile([v, 0.0, 0.0], (n, 1))


def test_on_the_plan_the_command_is_feed_forward_plus_the_lookahead_correction() -> None:
    yaw = 0.8
    states, controls = straight_plan(0.5, yaw)
    age = 0.33
    pose = (0.5 * age * math.cos(yaw), 0.5 * age * math.sin(yaw), yaw)
    vx, vy, omega = track(states, controls, 0.1, age, pose, LIMITS, PARAMS)
    # The plan state one period ahead is 0.5 * period further along the heading.
    assert vx == pytest.approx(0.5 + PARAMS.kp_xy * 0.5 * PARAMS.period_s)
    assert vy == pytest.approx(0.0, abs=1e-12)
    assert omega == pytest.approx(0.0, abs=1e-12)


def test_lateral_and_yaw_errors_are_corrected_in_the_body_frame() -> None:
    states, controls = np.zeros((11, 3)), np.zeros((10, 3))
    # Robot 0.1 m to the plan's right (world -y) and facing +y (yaw pi/2): world +y is body +x.
    params = TrackerParams(kp_xy=1.5, kp_yaw=0.5)
    vx, vy, omega = track(states, controls, 0.1, 0.0, (0.0, -0.1, math.pi / 2), LIMITS, params)
    assert vx == pytest.approx(1.5 * 0.1)
    assert vy == pytest.approx(0.0, abs=1e-12)
    assert omega == pytest.approx(0.5 * (-math.pi / 2))


def test_yaw_correction_is_wrapped_across_pi() -> None:
    states = np.tile([0.0, 0.0, math.pi - 0.05], (11, 1))
    _, _, omega = track(states, np.zeros((10, 3)), 0.1, 0.0, (0.0, 0.0, -math.pi + 0.05), LIMITS, PARAMS)
    assert omega == pytest.approx(-0.1 * PARAMS.kp_yaw)


def test_commands_are_clamped_to_the_limits() -> None:
    states, controls = np.zeros((11, 3)), np.zeros((10, 3))
    vx, vy, omega = track(states, controls, 0.1, 0.0, (-50.0, 50.0, 3.0), LIMITS, TrackerParams(kp_yaw=10.0))
    assert LIMITS.vx_min <= vx <= LIMITS.vx_max
    assert abs(vy) <= LIMITS.vy_max and abs(omega) == pytest.approx(LIMITS.omega_max)


def test_sample_and_shift_plan() -> None:
    states, controls = straight_plan(1.0, 0.0, n=4)
    state, control = sample_plan(states, controls, 0.1, 0.25)
    np.testing.assert_allclose(state, [0.25, 0.0, 0.0])
    np.testing.assert_allclose(control, [1.0, 0.0, 0.0])
    end_state, end_control = sample_plan(states, controls, 0.1, 9.0)
    np.testing.assert_allclose(end_state, states[-1])
    np.testing.assert_allclose(end_control, 0.0)
    shifted_states, shifted_controls = shift_plan(states, controls, 0.1, 0.15)
    np.testing.assert_allclose(shifted_states[:, 0], [0.15, 0.25, 0.35, 0.4, 0.4])
    np.testing.assert_allclose(shifted_controls[:, 0], [1.0, 1.0, 1.0, 0.0])


@pytest.mark.parametrize(
    ("plan_age", "pose_age", "scan_age"),
    [(0.6, 0.0, 0.0), (0.0, 0.6, 0.0), (0.0, 0.0, 0.6), (0.0, math.nan, 0.0)],
)
def test_stale_inputs_give_zero(plan_age: float, pose_age: float, scan_age: float) -> None:
    states, controls = straight_plan(0.5, 0.0)
    command = command_or_stop(states, controls, 0.1, plan_age, (0, 0, 0), pose_age, scan_age, LIMITS, PARAMS)
    assert command == ZERO_COMMAND


def test_missing_plan_gives_zero_and_fresh_inputs_track() -> None:
    states, controls = straight_plan(0.5, 0.0)
    assert command_or_stop(None, None, 0.1, 0.0, (0, 0, 0), 0.0, 0.0, LIMITS, PARAMS) == ZERO_COMMAND
    fresh = command_or_stop(states, controls, 0.1, 0.1, (0.05, 0, 0), 0.1, 0.1, LIMITS, PARAMS)
    assert fresh == track(states, controls, 0.1, 0.1, (0.05, 0, 0), LIMITS, PARAMS)
    assert fresh[0] > 0.4


def test_malformed_plan_raises_value_error() -> None:
    with pytest.raises(ValueError, match="plan must be"):
        track(np.zeros((5, 3)), np.zeros((5, 3)), 0.1, 0.0, (0, 0, 0), LIMITS, PARAMS)


def test_a_plan_solved_for_a_robot_elsewhere_is_not_followed() -> None:
    # The plan expects the robot 0.05 m along x now; a pose 0.6 m to the side (an odometry jump,
    # a pose from before a gap) would be dragged back by the correction term: zero instead.
    states, controls = straight_plan(0.5, 0.0)
    for offset, moves in ((0.6, False), (0.3, True)):
        pose = (0.05, offset, 0.0)
        command = command_or_stop(states, controls, 0.1, 0.1, pose, 0.0, 0.0, LIMITS, PARAMS)
        assert (command != ZERO_COMMAND) is moves
