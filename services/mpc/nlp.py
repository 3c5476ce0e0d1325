"""Nonlinear MPC of paper section III.D (eqs. 11-15): CasADi multiple shooting, IPOPT or RTI.

Problem (built once per controller, in SX; each tick only parameter values change):

    min  sum_{k<N} [e_k'Q e_k + u_k'R u_k + R_jerk |u_k - u_{k-1}|^2 + J_obs,k(x_k)]
         + Q_T e_N'Q e_N + J_obs,N(x_N)
    s.t. x_0 = x0,  x_{k+1} = f(x_k, u_k) (holonomic forward Euler, eq. 11),  u in the box

with u_{-1} the previously applied command and every weight a parameter, so a tuner can change
theta without a rebuild. J_obs,k is the sigmoid barrier of eq. 14 in its tanh form,
W/2 (1 - tanh(alpha/2 (d - r))), summed over the M half-planes (p_j, n_j) of state k, with
d = n_j'(x_k - p_j) the signed distance to plane j. The planes are parameters (4 x M(N+1),
state-major), chosen each tick around the warm-start positions of the predicted states
(``reference.horizon_obstacles``). This is a deliberate change from the paper, which applies the
barrier to the Euclidean distances to the M returns nearest to the robot's current position, for
every state; the measured reasons are in the docstring of ``services.mpc.reference``.

The reference (eq. 15) starts where the previous tick's reference expected to be, at most
``ref_max_lead_m`` ahead of the closest path point (``reference.advancing_start``; re-anchoring
every tick stalled the robot in front of obstacles beside the path).

Yaw error: the quadratic term on e_psi uses the smooth periodic 2 (1 - cos e_psi) instead of
e_psi^2. It equals e_psi^2 to fourth order, has no 2*pi jump at +-pi (the reference code's bug)
and, unlike atan2(sin e, cos e)^2, no kink at e = +-pi for a Newton method to trip on.

Solvers (``MpcParams.solver``), behind the same ``solve``:
- "ipopt": full solve; MUMPS, shifted primal and dual warm start (lam_x0, lam_g0 with
  warm_start_init_point and a small mu_init), adaptive mu, no NLP scaling, no MUMPS scaling:
  each chosen by closed-loop measurement (median 12 -> 4 ms against plain warm-started IPOPT).
- "rti": real-time iteration, one SQP step per tick (sqpmethod, max_iter 1, no line search).
  The Hessian is a convex generalised Gauss-Newton model built here (see ``_barrier_curvature``)
  rather than CasADi's convexify: "regularize" shifts the whole Hessian by a Gershgorin bound
  and damped the steps so much that even 3 SQP iterations per tick stayed 4.6 cm from IPOPT in
  the corridor benchmark (Gauss-Newton, 1 iteration: 2.3 cm there; both measured with the
  earlier point barrier), and the eigen-based strategies fail in CasADi 3.8.2 (they crash
  ``stats()`` here; elsewhere they were seen to return the initial guess). QP solver osqp
  (eps 1e-4: looser changed no trajectory); qrqp was faster at the median but showed 30 ms
  spikes at p99, as others saw before.
  RTI needs a converged point to start from: the first tick of an episode, and the tick after a
  failure, are full IPOPT solves. A poor step falls back to a full IPOPT solve in the same tick:
  non-finite values; a residual max |x_0 - x0, x_{k+1} - f(x_k, u_k)| above ``RTI_MAX_RESIDUAL``
  (a good warm-started step leaves < 1e-3 m; this is also how a failed QP shows, since
  sqpmethod reports no QP status: an osqp capped at 3 iterations left 0.07-0.34 m); or a cost
  above ``RTI_COST_JUMP`` times the shifted guess's cost (a step must not make the plan worse).

``MpcPolicy`` turns solve results into the plan to publish: on failure the last good plan,
shifted by the elapsed time, for at most ``failure_hold_s``, then none (zero command). It never
locks out: the next successful solve is published as usual.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from services.mpc.reference import advancing_start, horizon_obstacles, reference_trajectory
from services.mpc.tracker import shift_plan
from shared.params import TUNABLE_NAMES, MpcParams, RobotLimits

FloatArray = NDArray[np.float64]

NX = 3  # state (p_x [m], p_y [m], psi [rad])
NU = 3  # control (v_x [m/s], v_y [m/s], omega [rad/s]), body frame

# RTI step acceptance (see module docstring). The residual is max |x_0 - x0, x_{k+1} - f(x_k, u_k)|
# [m or rad] after the step; a good warm-started step leaves it below 1e-3.
RTI_MAX_RESIDUAL = 0.02
RTI_COST_JUMP = 2.0  # accepted cost <= RTI_COST_JUMP * cost(shifted guess) + RTI_COST_SLACK
RTI_COST_SLACK = 1.0

IPOPT_OPTIONS: dict[str, Any] = {
    "print_time": False,
    "calc_lam_p": False,
    "ipopt.nlp_scaling_method": "none",
    "ipopt.mu_strategy": "adaptive",
    "ipopt.mumps_permuting_scaling": 0,
    "ipopt.mumps_scaling": 0,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.linear_solver": "mumps",
    "ipopt.tol": 1e-6,
    "ipopt.acceptable_tol": 1e-4,
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
    "ipopt.warm_start_slack_bound_push": 1e-6,
    "ipopt.mu_init": 1e-3,
}

RTI_OPTIONS: dict[str, Any] = {
    "print_time": False,
    "calc_lam_p": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": False,
    "max_iter": 1,
    "max_iter_ls": 0,
    "hessian_approximation": "exact",  # with the Gauss-Newton "hess_lag" given at build time
    "qpsol": "osqp",
    "qpsol_options": {
        "error_on_fail": False,
        "warm_start_primal": True,
        "warm_start_dual": True,
        "osqp": {"verbose": False, "eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 4000, "polish": False},
    },
}


class MpcInputError(ValueError):
    """An input to the MPC (pose, path, obstacles, weights) with the wrong shape or value."""


@dataclass(frozen=True)
class MpcSolution:
    """One tick's result. ``states``/``controls`` are the plan; garbage when ``success`` is false."""

    states: FloatArray  # (N+1, 3) [m, m, rad], states[0] = x0
    controls: FloatArray  # (N, 3) body frame [m/s, m/s, rad/s]
    solve_ms: float  # wall time of the solver call(s) [ms]
    iterations: int  # solver iterations (RTI: 1, plus IPOPT's on a fallback)
    status: str  # solver return status; "rti" for an accepted RTI step, "rti->ipopt:..." on fallback
    cost: float  # objective value J at the returned point
    success: bool
    reference: FloatArray  # (N+1, 3) the reference tracked this tick


class _BufferedCall:
    """A CasADi Function called through its zero-copy buffer, on float64 numpy arrays.

    Why: the ordinary call converts every numpy argument to a DM element by element, about
    0.13 us per entry in CasADi 3.8; the 4 x M(N+1) half-plane parameters (2,618 entries with the
    defaults) made that 0.3 ms per call, a fifth of an RTI tick. Every input must be given on
    every call (the buffer would otherwise keep pointing at the previous call's arrays).
    """

    def __init__(self, function: ca.Function, outputs: tuple[str, ...]) -> None:
        self._buffer: Any  # casadi's stubs lack the one-argument (memoryview) form of set_arg
        self._buffer, self._trigger = function.buffer()
        self._inputs = {function.name_in(i): (i, function.nnz_in(i)) for i in range(function.n_in())}
        self._outputs = [(function.index_out(name), name, function.nnz_out(name)) for name in outputs]

    def __call__(self, **inputs: FloatArray | float) -> dict[str, FloatArray]:
        if set(inputs) != set(self._inputs):
            raise TypeError(f"need exactly the inputs {sorted(self._inputs)}, got {sorted(inputs)}")
        alive = []  # the buffer holds raw pointers: keep the arrays until the call returns
        for name, value in inputs.items():
            index, size = self._inputs[name]
            array = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (size,)))
            alive.append(array)
            self._buffer.set_arg(index, array.data)
        results = {name: np.empty(size) for _, name, size in self._outputs}
        for index, name, _ in self._outputs:
            self._buffer.set_res(index, results[name].data)
        self._trigger()
        return results

    def stats(self) -> dict[str, Any]:
        """Solver statistics: return status and iteration count of the last call (timers accumulate)."""
        return dict(self._buffer.stats())


def _barrier(position: ca.SX, planes: ca.SX, w: ca.SX, alpha: ca.SX, r: ca.SX) -> ca.SX:
    """Sum over barrier half-planes of W/2 (1 - tanh(alpha/2 (d - r))) (eq. 14, overflow-free form).

    Each column of ``planes`` is a LiDAR return p and the unit normal n pointing from it towards
    the predicted state's warm-start position; d = n'(x - p) is the signed distance to the
    half-plane through p (see ``services.mpc.reference.horizon_obstacles`` for why).
    """
    d = (position[0] - planes[0, :]) * planes[2, :] + (position[1] - planes[1, :]) * planes[3, :]
    return ca.sum2(w / 2 * (1 - ca.tanh(alpha / 2 * (d - r))))


def _barrier_curvature(position: ca.SX, planes: ca.SX, w: ca.SX, alpha: ca.SX, r: ca.SX) -> ca.SX:
    """PSD 2x2 Hessian of the barrier in the position: sum_j max(b''(d_j), 0) n_j n_j'.

    b(d) = W/2 (1 - tanh(z)), z = alpha/2 (d - r): b'' = W alpha^2/4 sech^2(z) tanh(z); d is linear
    in the position, so this is the exact Hessian with its negative curvature clipped.
    """
    block = ca.SX.zeros(2, 2)
    for j in range(planes.shape[1]):
        normal = planes[2:4, j]
        z = alpha / 2 * (ca.dot(position - planes[0:2, j], normal) - r)
        curvature = ca.fmax(w * alpha**2 / 4 * (1 - ca.tanh(z) ** 2) * ca.tanh(z), 0)
        block += curvature * (normal @ normal.T)
    return block


def _dynamics(x: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    """Holonomic forward-Euler step (eq. 11): body-frame velocity rotated by the yaw."""
    c, s = ca.cos(x[2]), ca.sin(x[2])
    return ca.vertcat(x[0] + (u[0] * c - u[1] * s) * dt, x[1] + (u[0] * s + u[1] * c) * dt, x[2] + u[2] * dt)


class MpcController:
    """The MPC of eqs. 11-14 for one robot: build once, then ``solve`` every tick.

    Not thread-safe (it owns the warm start). Decision vector: all states then all controls,
    column by column; parameter vector: x0 (3), reference (N+1, 3), barrier half-planes
    (N+1, M, 4) = (px, py, nx, ny) per state, u_prev (3), theta (11), each flattened row-major.
    """

    def __init__(self, params: MpcParams, limits: RobotLimits) -> None:
        self.params = params
        self.limits = limits
        n, m = params.horizon, params.n_obstacles
        self.n, self.m = n, m
        self.n_w = NX * (n + 1) + NU * n
        self.n_g = NX * (n + 1)

        # Variables and parameters.
        xs = ca.SX.sym("X", NX, n + 1)
        us = ca.SX.sym("U", NU, n)
        x0 = ca.SX.sym("x0", NX)
        ref = ca.SX.sym("ref", NX, n + 1)
        obs = ca.SX.sym("obs", 4, m * (n + 1))  # M barrier half-planes (p, n) per predicted state
        u_prev = ca.SX.sym("u_prev", NU)
        theta = ca.SX.sym("theta", len(TUNABLE_NAMES))
        th = dict(zip(TUNABLE_NAMES, ca.vertsplit(theta), strict=True))
        w = ca.veccat(xs, us)
        p = ca.vertcat(x0, ca.vec(ref), ca.vec(obs), u_prev, theta)
        self.n_p = p.shape[0]

        # Objective (eqs. 12-14), split into its quadratic part and the yaw and barrier terms.
        stage_weight = [1.0] * n + [th["Q_T"]]  # Q on x_0..x_{N-1}, Q_T * Q on x_N
        quadratic = ca.SX(0)
        for k in range(n + 1):
            e = xs[:2, k] - ref[:2, k]
            quadratic += stage_weight[k] * (th["Q_x"] * e[0] ** 2 + th["Q_y"] * e[1] ** 2)
        for k in range(n):
            du = us[:, k] - (u_prev if k == 0 else us[:, k - 1])
            quadratic += th["R_vx"] * us[0, k] ** 2 + th["R_vy"] * us[1, k] ** 2 + th["R_omega"] * us[2, k] ** 2
            quadratic += th["R_jerk"] * ca.sumsqr(du)
        yaw_error = [xs[2, k] - ref[2, k] for k in range(n + 1)]
        cost = quadratic
        for k in range(n + 1):
            cost += stage_weight[k] * th["Q_psi"] * 2 * (1 - ca.cos(yaw_error[k]))
            cost += _barrier(xs[:2, k], obs[:, k * m : (k + 1) * m], th["W_obs"], th["alpha_obs"], th["r_obs"])

        # Constraints: initial state and multiple-shooting continuity, all equalities.
        g = [xs[:, 0] - x0] + [xs[:, k + 1] - _dynamics(xs[:, k], us[:, k], params.dt) for k in range(n)]
        nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)}
        self.objective = ca.Function("mpc_cost", [w, p], [cost], ["w", "p"], ["J"])
        self.constraints = ca.Function("mpc_g", [w, p], [nlp["g"]], ["w", "p"], ["g"])

        # Bounds: only the controls are boxed.
        lower = np.tile([limits.vx_min, -limits.vy_max, -limits.omega_max], n)
        upper = np.tile([limits.vx_max, limits.vy_max, limits.omega_max], n)
        self.lbw = np.concatenate((np.full(NX * (n + 1), -np.inf), lower))
        self.ubw = np.concatenate((np.full(NX * (n + 1), np.inf), upper))

        # RTI Hessian: a convex (generalised Gauss-Newton) model of the Lagrangian's. The quadratic
        # part is exact; 2(1 - cos e) = (2 sin(e/2))^2 gets its Gauss-Newton curvature
        # 2 cos^2(e/2); each half-plane barrier term has the rank-one Hessian b''(d) n n', kept where
        # b'' > 0 and dropped elsewhere (an exact per-term eigenvalue clip); the dynamics' second
        # derivatives are dropped. PSD by construction: no convexify step is needed.
        hess = ca.hessian(quadratic, w)[0]
        for k in range(n + 1):
            i = NX * k
            hess[i + 2, i + 2] += stage_weight[k] * th["Q_psi"] * 2 * ca.cos(yaw_error[k] / 2) ** 2
            hess[i : i + 2, i : i + 2] += _barrier_curvature(
                xs[:2, k], obs[:, k * m : (k + 1) * m], th["W_obs"], th["alpha_obs"], th["r_obs"]
            )
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", self.n_g)
        self.gauss_newton_hessian = ca.Function(
            "mpc_hess_ggn", [w, p, lam_f, lam_g], [lam_f * hess], ["x", "p", "lam_f", "lam_g"], ["hess"]
        )

        results = ("x", "f", "g", "lam_x", "lam_g")
        ipopt = ca.nlpsol("mpc_ipopt", "ipopt", nlp, {**IPOPT_OPTIONS, "ipopt.max_iter": params.max_iter})
        self._ipopt = _BufferedCall(ipopt, results)
        self._rti = None
        if params.solver == "rti":
            options = {**RTI_OPTIONS, "hess_lag": self.gauss_newton_hessian}
            self._rti = _BufferedCall(ca.nlpsol("mpc_rti", "sqpmethod", nlp, options), results)
        self._cost = _BufferedCall(self.objective, ("J",))
        self._theta = np.array([params.theta()[name] for name in TUNABLE_NAMES])
        self._warm: tuple[FloatArray, FloatArray, FloatArray] | None = None  # (w, lam_x, lam_g)
        self._expected: FloatArray | None = None  # last reference's state 1 (x, y) [m]

    # -- configuration ---------------------------------------------------------------------

    def set_weights(self, theta: Mapping[str, float]) -> None:
        """Replace some or all of the 11 tunable weights (validated against their bounds); no rebuild."""
        unknown = set(theta) - set(TUNABLE_NAMES)
        if unknown:
            raise MpcInputError(f"unknown MPC weight(s): {', '.join(sorted(unknown))}")
        try:
            checked = MpcParams.model_validate({**self.params.model_dump(), **theta})
        except ValueError as error:
            raise MpcInputError(f"invalid MPC weights: {error}") from None
        self.params = checked
        self._theta = np.array([checked.theta()[name] for name in TUNABLE_NAMES])

    def reset(self) -> None:
        """Forget the warm start and the reference progress (new episode)."""
        self._warm = None
        self._expected = None

    # -- numeric helpers -------------------------------------------------------------------

    def parameters(
        self, x0: FloatArray, reference: FloatArray, obstacles: FloatArray, u_prev: FloatArray
    ) -> FloatArray:
        """The NLP parameter vector; ``obstacles`` is (N+1, M, 4) half-planes, or (M, 4) for every state."""
        planes = np.asarray(obstacles, dtype=np.float64)
        if planes.shape not in ((self.n + 1, self.m, 4), (self.m, 4)):
            raise MpcInputError(f"obstacles must be ({self.n + 1}, {self.m}, 4) or ({self.m}, 4), got {planes.shape}")
        per_state = np.broadcast_to(planes, (self.n + 1, self.m, 4))
        return np.concatenate((x0, reference.reshape(-1), per_state.reshape(-1), u_prev, self._theta))

    def split(self, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Decision vector -> states (N+1, 3), controls (N, 3)."""
        k = NX * (self.n + 1)
        return w[:k].reshape(self.n + 1, NX), w[k:].reshape(self.n, NU)

    def _initial_guess(self, x0: FloatArray, reference: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Warm start shifted by one step, or (cold) the reference states and zero controls."""
        if self._warm is None:
            states, controls = reference.copy(), np.zeros((self.n, NU))
            states[0] = x0
            return np.concatenate((states.reshape(-1), controls.reshape(-1))), np.zeros(self.n_w), np.zeros(self.n_g)
        w, lam_x, lam_g = self._warm
        nx = NX * (self.n + 1)
        w = np.concatenate((_shift(w[:nx], NX), _shift(w[nx:], NU)))
        w[:NX] = x0
        lam_x = np.concatenate((_shift(lam_x[:nx], NX), _shift(lam_x[nx:], NU)))
        return w, lam_x, _shift(lam_g, NX)

    # -- solve -----------------------------------------------------------------------------

    def solve(self, x0: object, path: object, obstacle_points: object, u_prev: object = (0.0, 0.0, 0.0)) -> MpcSolution:
        """One MPC tick. All inputs in the world frame: x0 (x, y, psi), path (K, 2), points (P, 2|3).

        ``u_prev`` is the command applied since the previous tick (the jerk term's u_{-1}).
        Never raises on solver failure: check ``success``.
        """
        prm = self.params
        try:
            pose = np.asarray(x0, dtype=np.float64).reshape(-1)
            s0 = None
            if self._expected is not None and pose.shape == (NX,):
                s0 = advancing_start(path, pose[:2], self._expected, prm.ref_max_lead_m)
            reference = reference_trajectory(path, pose, prm.v_ref, self.n, prm.dt, s0=s0)
            guess = self._initial_guess(pose, reference)
            predicted = guess[0][: NX * (self.n + 1)].reshape(self.n + 1, NX)
            obstacles = horizon_obstacles(obstacle_points, predicted[:, :2], self.m, prm.obstacle_radius_m)
        except ValueError as error:
            raise MpcInputError(str(error)) from None
        self._expected = reference[1, :2].copy()
        u_last = np.asarray(u_prev, dtype=np.float64).reshape(-1)
        if u_last.shape != (NU,) or not np.all(np.isfinite(u_last)):
            raise MpcInputError(f"u_prev must be 3 finite numbers, got {np.asarray(u_prev).tolist()!r}")
        p = self.parameters(pose, reference, obstacles, u_last)

        if self._rti is not None and self._warm is not None:
            result, elapsed, status = self._rti_step(guess, p)
            iterations = 1
            if result is None:
                result, more_ms, iterations_ipopt, ipopt_status = self._ipopt_solve(guess, p)
                elapsed += more_ms
                iterations += iterations_ipopt
                status = f"rti->ipopt:{status}:{ipopt_status}"
                success = ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
            else:
                success = True
        else:
            result, elapsed, iterations, status = self._ipopt_solve(guess, p)
            success = status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")

        w = result["x"]
        success = success and bool(np.all(np.isfinite(w)))
        if success:
            self._warm = (w, result["lam_x"], result["lam_g"])
        else:
            self._warm = None
        states, controls = self.split(w)
        return MpcSolution(
            states=states,
            controls=controls,
            solve_ms=elapsed,
            iterations=iterations,
            status=status,
            cost=float(result["f"][0]),
            success=success,
            reference=reference,
        )

    def _ipopt_solve(
        self, guess: tuple[FloatArray, ...], p: FloatArray
    ) -> tuple[dict[str, FloatArray], float, int, str]:
        w0, lam_x0, lam_g0 = guess
        start = time.perf_counter()
        result = self._ipopt(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=0.0, ubg=0.0)
        elapsed = (time.perf_counter() - start) * 1e3
        stats = self._ipopt.stats()
        return result, elapsed, int(stats.get("iter_count", 0)), str(stats.get("return_status", "unknown"))

    def _rti_step(
        self, guess: tuple[FloatArray, ...], p: FloatArray
    ) -> tuple[dict[str, FloatArray] | None, float, str]:
        """One SQP step; the result, or ``None`` with the reason when the step is poor."""
        assert self._rti is not None
        w0, lam_x0, lam_g0 = guess
        start = time.perf_counter()
        result = self._rti(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=0.0, ubg=0.0)
        elapsed = (time.perf_counter() - start) * 1e3
        w, g, cost = result["x"], result["g"], float(result["f"][0])
        stats = self._rti.stats()
        status = str(stats.get("return_status", "unknown"))
        if status not in ("Maximum_Iterations_Exceeded", "Solve_Succeeded"):
            return None, elapsed, f"qp:{status}"
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(g)) and math.isfinite(cost)):
            return None, elapsed, "non-finite"
        if float(np.max(np.abs(g))) > RTI_MAX_RESIDUAL:
            return None, elapsed, "residual"
        guess_cost = float(self._cost(w=w0, p=p)["J"][0])
        if cost > RTI_COST_JUMP * guess_cost + RTI_COST_SLACK:
            return None, elapsed, "cost-jump"
        return result, elapsed, "rti"


def _shift(values: FloatArray, block: int) -> FloatArray:
    """Drop the first ``block`` entries and repeat the last block (a one-step receding shift)."""
    return np.concatenate((values[block:], values[-block:]))


@dataclass(frozen=True)
class Plan:
    """A plan to publish: states (N+1, 3), controls (N, 3), step dt [s], time of states[0] [s]."""

    states: FloatArray
    controls: FloatArray
    dt: float
    stamp_s: float


class MpcPolicy:
    """Failure policy between the solver and the publisher.

    ``update`` returns the plan to publish now: the new plan after a success; after a failure
    the last good plan shifted by the time elapsed since it, while that is within
    ``hold_s``; otherwise ``None`` (publish no plan: the tracker commands zero). A later
    success always resumes normal operation; there is no lockout.
    """

    def __init__(self, hold_s: float, dt: float) -> None:
        if not (hold_s >= 0.0 and dt > 0.0):
            raise ValueError(f"need hold_s >= 0 and dt > 0, got hold_s={hold_s}, dt={dt}")
        self.hold_s = hold_s
        self.dt = dt
        self.state = "idle"  # "ok" | "holding" | "stopped" | "idle" (no plan yet)
        self._last: Plan | None = None

    def update(self, solution: MpcSolution, now_s: float) -> Plan | None:
        """The plan to publish at time ``now_s`` [s] given this tick's ``solution``."""
        if solution.success:
            self._last = Plan(solution.states, solution.controls, self.dt, now_s)
            self.state = "ok"
            return self._last
        if self._last is None:
            self.state = "idle"
            return None
        elapsed = now_s - self._last.stamp_s
        if elapsed > self.hold_s:
            self.state = "stopped"
            return None
        self.state = "holding"
        states, controls = shift_plan(self._last.states, self._last.controls, self.dt, elapsed)
        return Plan(states, controls, self.dt, now_s)

    def reset(self) -> None:
        """Forget the last plan (new episode)."""
        self._last = None
        self.state = "idle"
