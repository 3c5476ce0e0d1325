"""Composite navigation score of the offline tuner (paper section III.E, eqs. 16-19).

One scenario run is summarised by :class:`ScenarioMetrics`; :func:`scenario_score` turns it into
the five metrics and the branch score of eq. 19, and :func:`aggregate` forms the weighted sum of
eq. 16 over the scenarios of a trial.

The metrics follow the paper:

* goal progress ``phi = max(0, (d0 - d_f) / d0)``;
* path efficiency ``eta = min(1, d0 / L)``;
* control smoothness ``s = exp(-jbar / 2)``, ``jbar`` the mean L1 norm of the command sequence's
  second difference over k = 1..K-2 (eq. 17);
* obstacle avoidance ``O = 0.5 (1 - f_danger) + 0.3 (1 - f_warning) + 0.2 min(dbar / 2, 1)``
  (eq. 18), danger ``d < 0.3 m``, warning ``0.3 <= d < 0.6 m``, ``dbar`` the mean per-scan
  clearance with each distance capped at 2 m;
* time efficiency ``tau = min(1, T_ref / T_elapsed)``, ``T_ref = d0 / 0.5 m/s`` (the paper's,
  ``[score] t_ref = "paper"``), or ``T_ref`` = the ground-truth route length the sim reports
  (``EpisodeResult.route_m``) / v_max (``t_ref = "route"``, :func:`time_reference`;
  ``ScenarioMetrics.t_ref_s``).

The paper's T_ref assumes a robot slower than 0.5 m/s: ours drives faster wherever it can, so
with it tau is 1 on every tuning task and the score cannot tell a faster set from a slower one.
The route reference is the clutter metric's T_opt, a time only a robot driving the shortest
collision-free route at full speed comes near.

Where the equations are undefined or reward doing nothing, this module decides as follows (the
authors' implementation scored a robot that never moved at 0.25, with ``eta = 1`` for zero path
length):

* A collision counts as not reached, whatever ``reached`` says (branch ``"collision"``).
* Not-reached branch: eq. 19 as written, ``0.25 phi + 0.1 eta + 0.1 s + 0.15 O``, except for a
  robot that never moved (path length below ``MIN_MOVE_M``): it scores 0. As written, eq. 19
  pays ``0.1 s + 0.15 O`` (up to 0.25) to a robot standing still in open space (zero commands
  are perfectly smooth, standing still is perfectly safe), which would outscore honest failures.
* ``eta = min(1, d0 / L)`` as in eq. 18; for ``L ~ 0`` it is 1 if the goal was reached (there
  was nothing to travel) and 0 otherwise (a robot that never moved is not efficient).
* Fewer than 3 commands leave no second difference: ``s = 1`` if the goal was reached (nothing
  rough was commanded), else ``s = 0`` (a failed run earns no credit it cannot show).
* No scans: ``O = 0`` in both branches; safety that was not observed earns nothing. A scan with
  no return (``inf``) counts as clear, i.e. a clearance of the 2 m cap.
* ``tau`` is only defined when the goal is reached; it is reported as 0 otherwise (unused), and
  an elapsed time of ~0 s gives ``tau = 1``.
* ``d0`` must be at least ``MIN_D0_M``: a scenario whose goal sequence has no length cannot be
  scored (it is a scenario definition error, raised as :class:`ScoreInputError`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from shared.params import TimeReference
from shared.schemas.messages import EpisodeResult

DANGER_M = 0.3  # [m] clearance below which a scan is in the danger zone
WARNING_M = 0.6  # [m] clearance below which a scan is in the warning zone
CLEARANCE_CAP_M = 2.0  # [m] per-scan clearance cap in the mean clearance dbar
TAU_REF_SPEED = 0.5  # [m/s] speed that defines the reference time T_ref = d0 / 0.5
MIN_D0_M = 1e-3  # [m] shortest scoreable initial distance to go
MIN_PATH_M = 1e-6  # [m] path length below which eta is undefined
MIN_MOVE_M = 0.05  # [m] a failed run shorter than this never moved: it scores 0
MIN_ELAPSED_S = 1e-9  # [s] elapsed time below which tau is 1

Branch = Literal["reached", "not_reached", "collision"]


class ScoreInputError(ValueError):
    """Metrics or weights that cannot be scored; the message names the offending field."""


def _finite_nonnegative(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ScoreInputError(f"{name} must be finite and >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class ScenarioMetrics:
    """What one scenario run measured: the inputs of eqs. 17-19.

    Arrays are copied to read-only float64 arrays on construction, so a metrics object cannot
    change after it was scored.
    """

    reached: bool  # all goals of the sequence reached within tolerance
    collision: bool  # the robot touched an obstacle
    d0: float  # [m] initial distance to go: length of the goal-sequence polyline
    d_final: float  # [m] distance still to go at the end of the run
    path_length: float  # [m] arc length L actually travelled
    commands: np.ndarray = field(repr=False)  # (K, 3) body-frame commands (vx, vy, omega)
    scan_min_distances: np.ndarray = field(repr=False)  # (S,) per-scan minimum LiDAR distance [m]
    elapsed_s: float  # [s] run time until the end of the scenario
    t_ref_s: float | None = None  # [s] T_ref of tau; None: the paper's d0 / TAU_REF_SPEED

    def __post_init__(self) -> None:
        d0 = _finite_nonnegative("d0", self.d0)
        if d0 < MIN_D0_M:
            raise ScoreInputError(f"d0 must be >= {MIN_D0_M} m (a goal sequence with length), got {d0!r}")
        object.__setattr__(self, "d0", d0)
        object.__setattr__(self, "d_final", _finite_nonnegative("d_final", self.d_final))
        object.__setattr__(self, "path_length", _finite_nonnegative("path_length", self.path_length))
        object.__setattr__(self, "elapsed_s", _finite_nonnegative("elapsed_s", self.elapsed_s))
        if self.t_ref_s is not None:
            t_ref = _finite_nonnegative("t_ref_s", self.t_ref_s)
            if t_ref <= 0.0:
                raise ScoreInputError(f"t_ref_s must be > 0, got {t_ref!r}")
            object.__setattr__(self, "t_ref_s", t_ref)
        object.__setattr__(self, "reached", bool(self.reached))
        object.__setattr__(self, "collision", bool(self.collision))

        commands = np.array(self.commands, dtype=np.float64)
        if commands.size == 0:
            commands = commands.reshape(0, 3)
        if commands.ndim != 2 or commands.shape[1] != 3:
            raise ScoreInputError(f"commands must have shape (K, 3), got {commands.shape}")
        if not np.all(np.isfinite(commands)):
            raise ScoreInputError("commands must be finite")
        scans = np.array(self.scan_min_distances, dtype=np.float64).reshape(-1)
        if np.any(np.isnan(scans)) or np.any(scans < 0.0):
            raise ScoreInputError("scan_min_distances must be >= 0 (inf for a scan with no return), not NaN")
        commands.flags.writeable = False
        scans.flags.writeable = False
        object.__setattr__(self, "commands", commands)
        object.__setattr__(self, "scan_min_distances", scans)


@dataclass(frozen=True)
class ScoreBreakdown:
    """The five metrics of one scenario (as eqs. 17-18 define them) and the branch score (all in [0, 1])."""

    phi: float  # goal progress
    eta: float  # path efficiency
    smoothness: float  # s = exp(-jbar / 2)
    obstacle: float  # O, eq. 18
    tau: float  # time efficiency (0 when not reached)
    score: float  # J_s, eq. 19
    branch: Branch


def route_reference_time(route_m: float, v_max: float) -> float:
    """``T_ref`` of ``t_ref = "route"``: the ground-truth route length [m] over v_max [m/s], the
    clutter metric's T_opt (:func:`services.sim.episode.clutter_metric`)."""
    route_m, v_max = float(route_m), float(v_max)
    if not (math.isfinite(route_m) and route_m > 0.0 and math.isfinite(v_max) and v_max > 0.0):
        raise ScoreInputError(f"route reference time needs a route > 0 m and v_max > 0 m/s, got {route_m!r}, {v_max!r}")
    return route_m / v_max


def time_reference(result: EpisodeResult, t_ref: TimeReference, v_max: float) -> float | None:
    """``ScenarioMetrics.t_ref_s`` of an episode under ``[score] t_ref``: None for ``paper``; for
    ``route`` the length of the task's ground-truth route that the sim reports (``route_m``) over
    ``v_max``. A sim that knows no route for the task leaves it unscoreable (:class:`ScoreInputError`)."""
    if t_ref == "paper":
        return None
    if result.route_m is None:
        raise ScoreInputError(
            f"t_ref = 'route': the sim reports no ground-truth route for {result.world}/{result.task}"
        )
    return route_reference_time(result.route_m, v_max)


def mean_jerk(commands: np.ndarray) -> float:
    """``jbar`` of eq. 17: mean L1 norm of the second difference of a (K, 3) command sequence, K >= 3."""
    second = np.diff(commands, n=2, axis=0)
    return float(np.mean(np.sum(np.abs(second), axis=1)))


def obstacle_score(scan_min_distances: np.ndarray) -> float:
    """``O`` of eq. 18 from per-scan minimum distances [m]; 0 when there are no scans."""
    if scan_min_distances.size == 0:
        return 0.0
    f_danger = float(np.mean(scan_min_distances < DANGER_M))
    f_warning = float(np.mean((scan_min_distances >= DANGER_M) & (scan_min_distances < WARNING_M)))
    d_bar = float(np.mean(np.minimum(scan_min_distances, CLEARANCE_CAP_M)))
    return 0.5 * (1.0 - f_danger) + 0.3 * (1.0 - f_warning) + 0.2 * min(d_bar / 2.0, 1.0)


def scenario_score(m: ScenarioMetrics) -> ScoreBreakdown:
    """Per-scenario score ``J_s`` (eq. 19) with its metrics; degenerate cases as in the module docstring."""
    reached = m.reached and not m.collision
    branch: Branch = "reached" if reached else ("collision" if m.collision else "not_reached")

    phi = max(0.0, (m.d0 - m.d_final) / m.d0)
    moved = m.path_length >= MIN_PATH_M
    eta = min(1.0, m.d0 / m.path_length) if moved else float(reached)
    has_second_difference = m.commands.shape[0] >= 3
    smoothness = math.exp(-mean_jerk(m.commands) / 2.0) if has_second_difference else float(reached)
    obstacle = obstacle_score(m.scan_min_distances)

    if reached:
        t_ref = m.d0 / TAU_REF_SPEED if m.t_ref_s is None else m.t_ref_s
        tau = 1.0 if m.elapsed_s < MIN_ELAPSED_S else min(1.0, t_ref / m.elapsed_s)
        score = 0.35 + 0.2 * eta + 0.15 * smoothness + 0.2 * obstacle + 0.1 * tau
    else:
        tau = 0.0
        moved = m.path_length >= MIN_MOVE_M
        score = 0.25 * phi + 0.1 * eta + 0.1 * smoothness + 0.15 * obstacle if moved else 0.0
    score = min(1.0, max(0.0, score))  # the weights sum to 1: only rounding can leave [0, 1]
    return ScoreBreakdown(phi, eta, smoothness, obstacle, tau, score, branch)


def aggregate(scores: Sequence[float], weights: Sequence[float]) -> float:
    """Trial score ``J = sum_s w_s J_s`` (eq. 16), the weights normalised to sum to 1.

    Raises :class:`ScoreInputError` for empty or mismatched inputs, non-finite values, negative
    weights, or weights that sum to zero.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if s.size == 0:
        raise ScoreInputError("aggregate needs at least one scenario score")
    if s.size != w.size:
        raise ScoreInputError(f"{s.size} scores but {w.size} weights")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(w))):
        raise ScoreInputError("scores and weights must be finite")
    if np.any(w < 0.0):
        raise ScoreInputError(f"weights must be >= 0, got {w.tolist()}")
    total = float(np.sum(w))
    if total <= 0.0:
        raise ScoreInputError("weights sum to zero")
    return float(np.dot(w / total, s))


def episode_metrics(result: EpisodeResult, t_ref_s: float | None = None) -> ScenarioMetrics:
    """The score inputs of one simulated episode (a stack failure counts as not reached); a reached
    goal counts the time to the goal, else all of the episode. ``t_ref_s``: tau's reference time
    (None: the paper's)."""
    elapsed = result.time_to_goal_s if result.success and result.time_to_goal_s is not None else result.elapsed_s
    return ScenarioMetrics(
        reached=result.success,
        collision=result.collision,
        d0=result.d0,
        d_final=result.d_remaining,
        path_length=result.path_length_m,
        commands=np.asarray(result.commands, dtype=float).reshape(-1, 3),
        scan_min_distances=np.asarray(result.scan_min_distances, dtype=float),
        elapsed_s=elapsed,
        t_ref_s=t_ref_s,
    )
