"""20 Hz tracker: turn the latest MPC plan into a body-frame velocity command (paper III.D).

Between two 10 Hz MPC solves the robot follows the plan open loop: the tracker samples the plan
at its current time (its age), feeds its control forward, and adds a proportional correction
towards the plan state one tracker period ahead (the pose the plan expects when the next
command lands), all rotated into the body frame and clamped to the robot limits. Any stale
input (plan, pose or scan older than ``stale_after_s``) or no plan at all gives a zero command:
a robot that cannot see or does not know where it is must stand still. So does a plan whose state
now lies more than ``max_offset_m`` from the pose: it was solved for a robot somewhere else (an
odometry jump, a pose from before a gap), and following it would drag the robot there.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from shared.geometry import wrap_angle
from shared.params import RobotLimits, TrackerParams

FloatArray = NDArray[np.float64]
Command = tuple[float, float, float]
ZERO_COMMAND: Command = (0.0, 0.0, 0.0)


def check_plan(states: object, controls: object, dt: float) -> tuple[FloatArray, FloatArray]:
    """Plan arrays as float (N+1, 3) states and (N, 3) controls; ``ValueError`` when malformed."""
    xs = np.asarray(states, dtype=np.float64)
    us = np.asarray(controls, dtype=np.float64)
    if xs.ndim != 2 or xs.shape[1] != 3 or us.ndim != 2 or us.shape[1] != 3 or len(xs) != len(us) + 1:
        raise ValueError(f"plan must be states (N+1, 3) and controls (N, 3), got {xs.shape} and {us.shape}")
    if len(us) == 0 or not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"plan needs N >= 1 steps and dt > 0, got N={len(us)}, dt={dt}")
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
        raise ValueError("plan contains non-finite values")
    return xs, us


def sample_plan(states: FloatArray, controls: FloatArray, dt: float, t: float) -> tuple[FloatArray, FloatArray]:
    """Plan state (linear interpolation) and control (zero-order hold) at plan time ``t`` [s].

    Before the plan start it holds the first state; after its end the last state with a zero
    control (the plan has nothing more to do).
    """
    n = len(controls)
    tau = min(max(t / dt, 0.0), float(n))
    k = min(int(tau), n - 1)
    frac = tau - k
    state = (1.0 - frac) * states[k] + frac * states[k + 1]
    control = controls[k] if t / dt < n else np.zeros(3)
    return state, control


def shift_plan(states: FloatArray, controls: FloatArray, dt: float, elapsed_s: float) -> tuple[FloatArray, FloatArray]:
    """The plan re-timed to start ``elapsed_s`` [s] later, same length and step (zero-padded at the end)."""
    shifted = [sample_plan(states, controls, dt, elapsed_s + k * dt) for k in range(len(states))]
    new_states = np.array([s for s, _ in shifted])
    new_controls = np.array([u for _, u in shifted[:-1]])
    return new_states, new_controls


def track(
    plan_states: object,
    plan_controls: object,
    plan_dt: float,
    plan_age_s: float,
    pose: object,
    limits: RobotLimits,
    params: TrackerParams,
) -> Command:
    """Body-frame command (vx [m/s], vy [m/s], omega [rad/s]) following the plan.

    ``plan_age_s`` is the time since the plan's first state; ``pose`` is (x, y, psi) in the
    plan's frame. Command = feed-forward control at plan time ``plan_age_s`` + gains times the
    error to the plan state at ``plan_age_s + period_s``; each axis clipped to ``limits``.
    """
    xs, us = check_plan(plan_states, plan_controls, plan_dt)
    x, y, psi = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
    if not all(math.isfinite(v) for v in (x, y, psi, plan_age_s)):
        raise ValueError(f"pose and plan age must be finite, got pose={(x, y, psi)}, age={plan_age_s}")
    now_state, u_ff = sample_plan(xs, us, plan_dt, plan_age_s)
    ahead, _ = sample_plan(xs, us, plan_dt, plan_age_s + params.period_s)
    # Feed-forward: the plan's body-frame velocity, expressed in the world with the plan's yaw.
    c, s = math.cos(now_state[2]), math.sin(now_state[2])
    vx_w = c * u_ff[0] - s * u_ff[1] + params.kp_xy * (ahead[0] - x)
    vy_w = s * u_ff[0] + c * u_ff[1] + params.kp_xy * (ahead[1] - y)
    omega = u_ff[2] + params.kp_yaw * wrap_angle(ahead[2] - psi)
    # World -> body frame with the robot's measured yaw.
    cr, sr = math.cos(psi), math.sin(psi)
    vx = cr * vx_w + sr * vy_w
    vy = -sr * vx_w + cr * vy_w
    return (
        min(max(vx, limits.vx_min), limits.vx_max),
        min(max(vy, -limits.vy_max), limits.vy_max),
        min(max(omega, -limits.omega_max), limits.omega_max),
    )


def plan_offset_m(plan_states: object, plan_controls: object, plan_dt: float, plan_age_s: float, pose: object) -> float:
    """Distance [m] from the measured position to where the plan expects the robot now."""
    xs, us = check_plan(plan_states, plan_controls, plan_dt)
    expected, _ = sample_plan(xs, us, plan_dt, plan_age_s)
    x, y = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3)[:2])
    return math.hypot(expected[0] - x, expected[1] - y)


def command_or_stop(
    plan_states: object | None,
    plan_controls: object | None,
    plan_dt: float,
    plan_age_s: float,
    pose: object | None,
    pose_age_s: float,
    scan_age_s: float,
    limits: RobotLimits,
    params: TrackerParams,
) -> Command:
    """``track`` when plan, pose and scan are all fresh; zero otherwise.

    A missing plan or pose (``None``), an age above ``params.stale_after_s`` (a non-finite age
    counts as stale: an unknown age is not a fresh one) or a plan offset above
    ``params.max_offset_m`` stops the robot.
    """
    ages = (plan_age_s, pose_age_s, scan_age_s)
    if plan_states is None or plan_controls is None or pose is None:
        return ZERO_COMMAND
    if not all(math.isfinite(a) and a <= params.stale_after_s for a in ages):
        return ZERO_COMMAND
    if plan_offset_m(plan_states, plan_controls, plan_dt, plan_age_s, pose) > params.max_offset_m:
        return ZERO_COMMAND
    return track(plan_states, plan_controls, plan_dt, plan_age_s, pose, limits, params)
