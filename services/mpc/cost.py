"""The MPC objective (paper eqs. 12-14) as named cost terms, after Nav2 MPPI's critics.

Each term is a small object with its own weights (entries of theta, or fixed params) that builds
its CasADi expression from the NLP's symbols (``Symbols``), stage by stage:

- ``squares(s, k)``: a weighted sum of squares of residuals affine in the decision vector. Its
  Hessian is constant and exact, and the RTI Gauss-Newton model takes it as it is.
- ``other(s, k)``: the rest (nonlinear, or linear like an L1 penalty), with ``curvature(s, k)``
  the PSD 3x3 model of its Hessian in the state x_k that RTI uses (None: zero curvature).

A term's stages are the states 0..N (``scope = "state"``), the controls 0..N-1 ("control"), or one
stage for the whole horizon ("horizon"). A term may also add constraint rows (``Clearance``); the
clearance-scaled control box (``SpeedBox``) is a numeric bound set each tick, not a cost.

Terms, in ``objective`` order (the weights are the MpcParams fields of the same names):

| term | stages | cost | weights |
|---|---|---|---|
| tracking | x_0..x_{N-1} | Q_x e_x^2 + Q_y e_y^2 + Q_psi 2 (1 - cos e_psi) | Q_x, Q_y, Q_psi |
| terminal | x_N | Q_T times the tracking cost of x_N | Q_T |
| barrier | x_0..x_N | sum_j W/2 (1 - tanh(alpha/2 (d_j - r))) over the M half-planes | W_obs, alpha_obs, r_obs |
| effort | u_0..u_{N-1} | R_vx v_x^2 + R_vy v_y^2 + R_omega omega^2 | R_vx, R_vy, R_omega |
| jerk | u_0..u_{N-1} | R_jerk \\|u_k - u_{k-1}\\|^2, u_{-1} the applied command | R_jerk |
| clearance | horizon | penalty sum(s) + SLACK_QUADRATIC \\|s\\|^2, rows \\|c - q\\| >= keep - s_k | clearance_penalty |

Summation order: the objective is the sum of all terms' squares, then of all their other parts;
each in the stage order states, controls, horizon, and term by term (``TERMS`` order) within a
stage. This is the floating-point order of the single cost block it replaced, so the cost, its
derivatives and the lock-step trajectories stayed the same to the last bit; a new term that is
appended keeps the others' order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from shared.params import TUNABLE_NAMES

FloatArray = NDArray[np.float64]
Scope = Literal["state", "control", "horizon"]

NX = 3  # state (p_x [m], p_y [m], psi [rad])
NU = 3  # control (v_x [m/s], v_y [m/s], omega [rad/s]), body frame
SLACK_QUADRATIC = 1.0e3  # [1/m^2] beside the L1 penalty; a slack of 1 cm costs 0.1 here, 100 there
DISTANCE_EPS_M = 1e-3  # keeps the distance differentiable at zero [m]


@dataclass(frozen=True)
class Symbols:
    """The NLP's symbols. Decision vector w = (X, U, S) column by column; parameter vector
    p = (x0, ref, obs, u_prev, theta, cpoints), each flattened column-major (see ``symbols``)."""

    xs: ca.SX  # (3, N+1) states
    us: ca.SX  # (3, N) controls
    slack: ca.SX  # (kc,) clearance slacks of states 1..kc [m]
    x0: ca.SX  # (3,) measured state
    ref: ca.SX  # (3, N+1) reference
    obs: ca.SX  # (4, M(N+1)) barrier half-planes (p_x, p_y, n_x, n_y), state-major
    u_prev: ca.SX  # (3,) the command applied since the previous tick
    th: dict[str, ca.SX]  # the tunable weights by name
    cpoints: ca.SX  # (2, kc D P) clearance returns, (state, disc, point)-major
    w: ca.SX
    p: ca.SX
    n: int  # horizon N
    m: int  # barrier half-planes per state M

    def stages(self, scope: Scope) -> range:
        """The stage indices of a scope."""
        return {"state": range(self.n + 1), "control": range(self.n), "horizon": range(1)}[scope]


def symbols(n: int, m: int, kc: int, n_clearance_points: int) -> Symbols:
    """Fresh symbols for horizon ``n``, ``m`` half-planes per state, ``kc`` constrained states and
    ``n_clearance_points`` clearance returns in all."""
    xs = ca.SX.sym("X", NX, n + 1)
    us = ca.SX.sym("U", NU, n)
    x0 = ca.SX.sym("x0", NX)
    ref = ca.SX.sym("ref", NX, n + 1)
    obs = ca.SX.sym("obs", 4, m * (n + 1))
    u_prev = ca.SX.sym("u_prev", NU)
    theta = ca.SX.sym("theta", len(TUNABLE_NAMES))
    slack = ca.SX.sym("S", kc)
    cpoints = ca.SX.sym("cpoints", 2, n_clearance_points)
    return Symbols(
        xs=xs,
        us=us,
        slack=slack,
        x0=x0,
        ref=ref,
        obs=obs,
        u_prev=u_prev,
        th=dict(zip(TUNABLE_NAMES, ca.vertsplit(theta), strict=True)),
        cpoints=cpoints,
        w=ca.veccat(xs, us, slack),
        p=ca.vertcat(x0, ca.vec(ref), ca.vec(obs), u_prev, theta, ca.vec(cpoints)),
        n=n,
        m=m,
    )


class CostTerm:
    """One named cost term (see the module docstring); the defaults contribute nothing."""

    name: ClassVar[str]
    scope: ClassVar[Scope]
    weights: ClassVar[tuple[str, ...]]  # the weights it owns

    def squares(self, s: Symbols, k: int) -> ca.SX | None:
        """Stage k's weighted sum of squares of affine residuals (exact Hessian), or None."""
        return None

    def other(self, s: Symbols, k: int) -> ca.SX | None:
        """Stage k's remaining cost, or None."""
        return None

    def curvature(self, s: Symbols, k: int) -> ca.SX | None:
        """PSD 3x3 Hessian model of ``other(s, k)`` in the state x_k (state scope), or None (zero)."""
        return None


def _position_squares(s: Symbols, k: int) -> ca.SX:
    e = s.xs[:2, k] - s.ref[:2, k]
    return s.th["Q_x"] * e[0] ** 2 + s.th["Q_y"] * e[1] ** 2


def _yaw_cost(weight: ca.SX, s: Symbols, k: int) -> ca.SX:
    """weight 2 (1 - cos e_psi): e_psi^2 to fourth order, periodic, smooth (see ``services.mpc.nlp``)."""
    return weight * 2 * (1 - ca.cos(s.xs[2, k] - s.ref[2, k]))


def _yaw_curvature(weight: ca.SX, s: Symbols, k: int) -> ca.SX:
    """Gauss-Newton Hessian of weight (2 sin(e/2))^2 = weight 2 (1 - cos e): residual r = 2 sin(e/2),
    Jacobian cos(e/2), so 2 weight cos^2(e/2) on the yaw."""
    block = ca.SX(3, 3)
    block[2, 2] = weight * 2 * ca.cos((s.xs[2, k] - s.ref[2, k]) / 2) ** 2
    return block


class Tracking(CostTerm):
    """Pose error to the reference on x_0..x_{N-1} (eq. 12's e_k'Q e_k, yaw in its periodic form)."""

    name = "tracking"
    scope = "state"
    weights = ("Q_x", "Q_y", "Q_psi")

    def squares(self, s: Symbols, k: int) -> ca.SX | None:
        return _position_squares(s, k) if k < s.n else None

    def other(self, s: Symbols, k: int) -> ca.SX | None:
        return _yaw_cost(s.th["Q_psi"], s, k) if k < s.n else None

    def curvature(self, s: Symbols, k: int) -> ca.SX | None:
        return _yaw_curvature(s.th["Q_psi"], s, k) if k < s.n else None


class Terminal(CostTerm):
    """Q_T times the tracking cost of the last state x_N."""

    name = "terminal"
    scope = "state"
    weights = ("Q_T",)

    def squares(self, s: Symbols, k: int) -> ca.SX | None:
        return s.th["Q_T"] * _position_squares(s, k) if k == s.n else None

    def other(self, s: Symbols, k: int) -> ca.SX | None:
        return _yaw_cost(s.th["Q_T"] * s.th["Q_psi"], s, k) if k == s.n else None

    def curvature(self, s: Symbols, k: int) -> ca.SX | None:
        return _yaw_curvature(s.th["Q_T"] * s.th["Q_psi"], s, k) if k == s.n else None


class Barrier(CostTerm):
    """The sigmoid obstacle barrier of eq. 14 on the M half-planes of each state (tanh form).

    Each column of the state's planes is a LiDAR return p and the unit normal n pointing from it
    towards the predicted state's warm-start position; d = n'(x - p) is the signed distance to the
    half-plane through p (see ``services.mpc.reference.horizon_obstacles`` for why)."""

    name = "barrier"
    scope = "state"
    weights = ("W_obs", "alpha_obs", "r_obs")

    def _planes(self, s: Symbols, k: int) -> ca.SX:
        return s.obs[:, k * s.m : (k + 1) * s.m]

    def other(self, s: Symbols, k: int) -> ca.SX | None:
        """sum_j W/2 (1 - tanh(alpha/2 (d_j - r))), the overflow-free form of W / (1 + exp(alpha (d - r)))."""
        planes, w, alpha, r = self._planes(s, k), s.th["W_obs"], s.th["alpha_obs"], s.th["r_obs"]
        position = s.xs[:2, k]
        d = (position[0] - planes[0, :]) * planes[2, :] + (position[1] - planes[1, :]) * planes[3, :]
        return ca.sum2(w / 2 * (1 - ca.tanh(alpha / 2 * (d - r))))

    def curvature(self, s: Symbols, k: int) -> ca.SX | None:
        """sum_j max(b''(d_j), 0) n_j n_j' on the position: b(d) = W/2 (1 - tanh(z)), z = alpha/2 (d - r),
        b'' = W alpha^2/4 sech^2(z) tanh(z); d is linear in the position, so this is the exact
        Hessian with each plane's negative curvature clipped."""
        planes, w, alpha, r = self._planes(s, k), s.th["W_obs"], s.th["alpha_obs"], s.th["r_obs"]
        position = s.xs[:2, k]
        inner = ca.SX.zeros(2, 2)
        for j in range(planes.shape[1]):
            normal = planes[2:4, j]
            z = alpha / 2 * (ca.dot(position - planes[0:2, j], normal) - r)
            inner += ca.fmax(w * alpha**2 / 4 * (1 - ca.tanh(z) ** 2) * ca.tanh(z), 0) * (normal @ normal.T)
        block = ca.SX(3, 3)
        block[0:2, 0:2] = inner
        return block


class Effort(CostTerm):
    """Control effort u_k'R u_k."""

    name = "effort"
    scope = "control"
    weights = ("R_vx", "R_vy", "R_omega")

    def squares(self, s: Symbols, k: int) -> ca.SX | None:
        u, th = s.us[:, k], s.th
        return th["R_vx"] * u[0] ** 2 + th["R_vy"] * u[1] ** 2 + th["R_omega"] * u[2] ** 2


class Jerk(CostTerm):
    """Control change R_jerk |u_k - u_{k-1}|^2, with u_{-1} the command applied since the last tick."""

    name = "jerk"
    scope = "control"
    weights = ("R_jerk",)

    def squares(self, s: Symbols, k: int) -> ca.SX | None:
        du = s.us[:, k] - (s.u_prev if k == 0 else s.us[:, k - 1])
        return s.th["R_jerk"] * ca.sumsqr(du)


class Clearance(CostTerm):
    """Footprint clearance of states 1..kc: the rows |c_i(x_k) - q| - keep_m + s_k >= 0 for each covering
    disc i and each of its returns q, and the exact (L1) penalty on the slacks s >= 0 (zero slack
    whenever the margin can be kept) with a small quadratic beside it (a strictly convex QP in the
    slacks: OSQP is slow on LPs).

    Distances to points, not to half-planes: a half-plane taken at a warm start that runs into a
    post faces straight back along the path and leaves only "stop" feasible; the distance lets
    the solver slide round the post."""

    name = "clearance"
    scope = "horizon"
    weights = ()  # clearance_penalty is a fixed parameter, not a tuned weight

    def __init__(self, penalty: float, discs: FloatArray, keep_m: float, per_disc: int) -> None:
        self.penalty = penalty  # [1/m]
        self.discs = discs  # (D, 2) disc centres in the body frame [m]
        self.keep_m = keep_m  # disc radius + margin [m]
        self.per_disc = per_disc  # returns per disc and state

    def squares(self, s: Symbols, k: int) -> ca.SX | None:
        return SLACK_QUADRATIC * ca.sumsqr(s.slack)

    def other(self, s: Symbols, k: int) -> ca.SX | None:
        return self.penalty * ca.sum1(s.slack)

    def rows(self, s: Symbols) -> list[ca.SX]:
        """The constraint rows (>= 0), (state, disc, return)-major."""
        rows = []
        for k in range(s.slack.shape[0]):
            x, y, yaw = s.xs[0, k + 1], s.xs[1, k + 1], s.xs[2, k + 1]
            c, sn = ca.cos(yaw), ca.sin(yaw)
            for i, (bx, by) in enumerate(self.discs):
                px, py = x + bx * c - by * sn, y + bx * sn + by * c
                j = (k * len(self.discs) + i) * self.per_disc
                block = s.cpoints[:, j : j + self.per_disc]
                d = ca.sqrt((px - block[0, :]) ** 2 + (py - block[1, :]) ** 2 + DISTANCE_EPS_M**2)
                rows.append(d.T - self.keep_m + s.slack[k])
        return rows


def default_terms(clearance: Clearance) -> tuple[CostTerm, ...]:
    """The terms of the MPC, in summation order."""
    return (Tracking(), Terminal(), Barrier(), Effort(), Jerk(), clearance)


SCOPES: tuple[Scope, ...] = ("state", "control", "horizon")


def _summed(terms: Sequence[CostTerm], s: Symbols, part: Literal["squares", "other"], start: ca.SX) -> ca.SX:
    total = start
    for scope in SCOPES:
        scoped = [term for term in terms if term.scope == scope]
        for k in s.stages(scope):
            for term in scoped:
                piece = getattr(term, part)(s, k)
                if piece is not None:
                    total += piece
    return total


def objective(terms: Sequence[CostTerm], s: Symbols) -> tuple[ca.SX, ca.SX]:
    """(cost, squares): the whole objective and its sum-of-squares part, in the documented order."""
    squares = _summed(terms, s, "squares", ca.SX(0))
    return _summed(terms, s, "other", squares), squares


def gauss_newton_hessian(terms: Sequence[CostTerm], s: Symbols, squares: ca.SX) -> ca.SX:
    """The convex RTI model of the objective's Hessian in w: the squares' exact Hessian plus each
    term's curvature model on its state (PSD by construction, so no convexify step is needed)."""
    hess = ca.hessian(squares, s.w)[0]
    state_terms = [term for term in terms if term.scope == "state"]
    for k in s.stages("state"):
        i = NX * k
        for term in state_terms:
            block = term.curvature(s, k)
            if block is not None:
                hess[i : i + NX, i : i + NX] += block
    return hess


def term_function(term: CostTerm, s: Symbols) -> ca.Function:
    """(w, p) -> (J, H): one term's cost and its RTI Hessian model, for tests and diagnostics."""
    cost, squares = objective((term,), s)
    hess = gauss_newton_hessian((term,), s, squares)
    return ca.Function(f"mpc_{term.name}", [s.w, s.p], [cost, hess], ["w", "p"], ["J", "H"])


@dataclass(frozen=True)
class SpeedBox:
    """The control box scaled by the predicted footprint clearance: slow through tight gaps, the full
    box in the open, and little sideways speed in tight space (crabbing sweeps up to the body's
    length, so there the body must face its way or turn in place).

    At a clearance of the margin |vx| is capped at ``v_tight`` and |vy| at ``vy_tight``, rising
    linearly to the full box at ``slow_clearance_m``; omega keeps its full box."""

    vx_min: float  # [m/s]
    vx_max: float  # [m/s]
    vy_max: float  # [m/s]
    omega_max: float  # [rad/s]
    v_tight: float  # [m/s]
    vy_tight: float  # [m/s]
    slow_clearance_m: float  # [m]
    margin_m: float  # [m]

    name: ClassVar[str] = "speed"

    def controls(self, clearance: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(lower, upper) (N, 3) for the clearance (N+1,) of the warm-start states [m]: control k is
        capped by the lesser of states k and k+1."""
        least = np.minimum(clearance[:-1], clearance[1:])
        span = max(self.slow_clearance_m - self.margin_m, 1e-6)
        ratio = np.clip((least - self.margin_m) / span, 0.0, 1.0)
        v_cap = np.minimum(self.v_tight + (self.vx_max - self.v_tight) * ratio, self.vx_max)
        vy_cap = np.minimum(self.vy_tight + (self.vy_max - self.vy_tight) * ratio, self.vy_max)
        omega = np.full(len(least), self.omega_max)
        lower = np.column_stack((np.maximum(self.vx_min, -v_cap), -vy_cap, -omega))
        return lower, np.column_stack((v_cap, vy_cap, omega))
