"""Nonlinear MPC of paper section III.D (eqs. 11-15): CasADi multiple shooting, IPOPT or RTI.

Problem (built once per controller, in SX; each tick only parameter values change; the cost is
the sum of the named terms of ``services.mpc.cost``: tracking, terminal, barrier, effort, jerk,
clearance):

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

Footprint clearance (issue 15; the sigmoid barrier stays as the comfort term the tuner weighs):
the body is covered by ``footprint_discs`` discs (``Footprint.covering_discs``), and for each
predicted state k = 1..kc (``clearance_steps``) and disc, |c_i(x_k) - q| >= radius + margin - s_k
for the ``clearance_planes`` returns q of the greedy half-plane cover around that disc's warm-start
centre. s_k >= 0 is one slack per state with the exact (L1) penalty ``clearance_penalty`` * s_k
(plus a small quadratic), so the NLP stays feasible when the robot is already too close, and
the slack is zero whenever the margin can be kept. The control box shrinks with the warm start's
footprint clearance (``speed_box``): slow through tight gaps, v_max in the open, and little
sideways speed in tight space, where the body must face its way or turn in place (crabbing sweeps
up to the body's length). Measured on a 5 cm post dead on a straight path 1 m ahead: the barrier
alone drove the body 7 cm into it; with the constraint it passes at 5.7 cm.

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
  The Hessian is a convex generalised Gauss-Newton model, each cost term's (``services.mpc.cost``),
  rather than CasADi's convexify: "regularize" shifts the whole Hessian by a Gershgorin bound
  and damped the steps so much that even 3 SQP iterations per tick stayed 4.6 cm from IPOPT in
  the corridor benchmark (Gauss-Newton, 1 iteration: 2.3 cm there; both measured with the
  earlier point barrier), and the eigen-based strategies fail in CasADi 3.8.2 (they crash
  ``stats()`` here; elsewhere they were seen to return the initial guess). QP solver osqp
  (eps 1e-3: with the clearance rows the QP dominates the tick; 1e-4 -> 1e-3 took the median
  from 1.26 to 0.88 ms in ``navstack bench mpc``, mean difference to IPOPT 8 -> 9 mm); qrqp was
  faster at the median but showed 30 ms spikes at p99, as others saw before.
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

from services.mpc.cost import (
    NU,
    NX,
    Clearance,
    SpeedBox,
    default_terms,
    gauss_newton_hessian,
    objective,
    symbols,
    term_function,
)
from services.mpc.reference import (
    FAR_SENTINEL_M,
    advancing_start,
    as_pose,
    horizon_obstacles,
    reference_trajectory,
)
from services.mpc.tracker import shift_plan
from shared.cells import first_per_cell
from shared.footprint import Footprint
from shared.geometry import finite_rows
from shared.moving import Movers
from shared.params import TUNABLE_NAMES, MpcParams, RobotLimits

FloatArray = NDArray[np.float64]

# RTI step acceptance (see module docstring). The residual is max |x_0 - x0, x_{k+1} - f(x_k, u_k)|
# [m or rad] after the step; a good warm-started step leaves it below 1e-3.
RTI_MAX_RESIDUAL = 0.02
RTI_COST_JUMP = 2.0  # accepted cost <= RTI_COST_JUMP * cost(shifted guess) + RTI_COST_SLACK
RTI_COST_SLACK = 1.0
RTI_STEPS = 2  # SQP steps at most per tick before the IPOPT fallback (the second only on a residual)
RETIRED_BUFFERS = 32  # used buffers a function keeps alive (about 0.5 MB each) before ``fresh`` copies it anew

# Clearance constraint inputs: half-planes are looked for this far from each disc's warm-start
# position [m], among returns thinned to one per CLEARANCE_VOXEL_M cell [m] (a plane covers the
# returns up to one voxel behind it, so this is also how far it may under-state a clearance).
CLEARANCE_SEARCH_M = 1.5
CLEARANCE_VOXEL_M = 0.01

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
        "osqp": {"verbose": False, "eps_abs": 1e-3, "eps_rel": 1e-3, "max_iter": 4000, "polish": False},
    },
}


class MpcInputError(ValueError):
    """An input to the MPC (pose, path, obstacles, weights) with the wrong shape or value."""


@dataclass(frozen=True, eq=False)
class Preparation:
    """A tick's solve up to its path (``MpcController.prepare``): its inputs, the warm start it
    was shifted from, and what was made of them."""

    pose: FloatArray  # (3,) x0
    obstacle_points: object
    movers: Movers | None
    warm: tuple[FloatArray, FloatArray, FloatArray] | None  # the held warm start it was made from
    guess: tuple[FloatArray, FloatArray, FloatArray]  # w, lam_x, lam_g: shifted to x0, within bounds
    obstacles: FloatArray  # (N+1, M, 4) half-planes
    clearance_points: FloatArray  # (kc, D, P, 2)
    bounds: tuple[FloatArray, FloatArray]  # (lbw, ubw)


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

    def __init__(
        self,
        function: ca.Function,
        outputs: tuple[str, ...],
        serialized: str | None = None,
        retired: tuple[_BufferedCall, ...] = (),
    ) -> None:
        self._function = function
        self._names = outputs
        self._serialized = serialized  # the function's serialization, made when ``fresh`` first copies it
        self._retired = retired  # used buffers of the same function, kept alive (see ``fresh``)
        self._used = False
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
        self._used = True
        self._trigger()
        return results

    def stats(self) -> dict[str, Any]:
        """Solver statistics: return status and iteration count of the last call (timers accumulate)."""
        return dict(self._buffer.stats())

    def fresh(self) -> _BufferedCall:
        """The same function with memory untouched by any call: ``self`` while it has not been
        called, else a new buffer. CasADi hands a new buffer the memory that an earlier buffer
        released, with that buffer's state (osqp's workspace, its step size rho among it) still in
        it, so the used buffers are kept alive: a new buffer then gets a memory of its own (0.6 ms,
        where deserializing a copy of the function took 70 ms, and serializing it 50 ms more the
        first time). After ``RETIRED_BUFFERS`` of them, a private copy deserialized from the
        function's serialization starts afresh, and the old memories go with the old function."""
        if not self._used:
            return self
        if len(self._retired) < RETIRED_BUFFERS:
            return _BufferedCall(self._function, self._names, self._serialized, (*self._retired, self))
        if self._serialized is None:
            self._serialized = self._function.serialize()
        return _BufferedCall(ca.Function.deserialize(self._serialized), self._names, self._serialized)


def _rollout(x0: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
    """States (N+1, 3) from ``x0`` under ``controls`` (N, 3): ``_dynamics`` in Python floats."""
    x, y, yaw = (float(v) for v in x0)
    out = [(x, y, yaw)]
    for vx, vy, omega in controls.tolist():
        c, s = math.cos(yaw), math.sin(yaw)
        x, y, yaw = x + (vx * c - vy * s) * dt, y + (vx * s + vy * c) * dt, yaw + omega * dt
        out.append((x, y, yaw))
    return np.array(out)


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

    def __init__(self, params: MpcParams, limits: RobotLimits, footprint: Footprint | None = None) -> None:
        # Numbers the validation of params lets through as inf but the NLP cannot take: an infinite
        # penalty makes every solve fail (Invalid_Number_Detected), an infinite box edge gives the
        # clearance-scaled box a NaN bound where the clearance is tight (inf * 0).
        numbers = {"mpc.clearance_penalty": params.clearance_penalty}
        numbers |= {f"limits.{name}": float(value) for name, value in limits.model_dump().items()}
        infinite = [f"{name} = {value!r}" for name, value in numbers.items() if not math.isfinite(value)]
        if infinite:
            raise MpcInputError(f"the MPC needs finite numbers, got {', '.join(infinite)}")
        self.params = params
        self.limits = limits
        self.footprint = footprint or Footprint()
        n, m = params.horizon, params.n_obstacles
        self.n, self.m = n, m
        discs, disc_radius = self.footprint.covering_discs(params.footprint_discs)
        self.discs = discs  # (D, 2) body frame [m]
        self.kc = min(params.clearance_steps, n)  # constrained states 1..kc, one slack each
        self.n_cp = params.clearance_planes
        self.n_w = NX * (n + 1) + NU * n + self.kc
        self.n_eq = NX * (n + 1)
        self.n_g = self.n_eq + self.kc * len(discs) * self.n_cp

        # Variables, parameters and the cost terms (``services.mpc.cost``).
        s = symbols(n, m, self.kc, self.kc * len(discs) * self.n_cp)
        self.symbols = s
        self.n_p = s.p.shape[0]
        keep_m = disc_radius + self.footprint.margin_m
        clearance = Clearance(params.clearance_penalty, discs, keep_m, self.n_cp)
        self.terms = default_terms(clearance)
        self.speed = SpeedBox(
            vx_min=limits.vx_min,
            vx_max=limits.vx_max,
            vy_max=limits.vy_max,
            omega_max=limits.omega_max,
            v_tight=params.v_tight,
            vy_tight=params.vy_tight,
            slow_clearance_m=params.slow_clearance_m,
            margin_m=self.footprint.margin_m,
        )

        # Objective (eqs. 12-14): the terms' sum, and its sum-of-squares part for the RTI Hessian.
        cost, squares = objective(self.terms, s)

        # Constraints: initial state and multiple-shooting continuity (equalities), then the
        # footprint clearance of states 1..kc (inequalities, >= 0): every covering disc at least
        # its radius plus the margin from each of its returns, less the state's slack.
        g = [s.xs[:, 0] - s.x0] + [s.xs[:, k + 1] - _dynamics(s.xs[:, k], s.us[:, k], params.dt) for k in range(n)]
        g += clearance.rows(s)
        nlp = {"x": s.w, "p": s.p, "f": cost, "g": ca.vertcat(*g)}
        self.objective = ca.Function("mpc_cost", [s.w, s.p], [cost], ["w", "p"], ["J"])
        self.constraints = ca.Function("mpc_g", [s.w, s.p], [nlp["g"]], ["w", "p"], ["g"])

        # Bounds: the controls are boxed (the box shrinks with clearance each tick, see
        # ``speed_box``), slacks are >= 0; equalities, then clearance rows >= 0.
        self.lbg = np.zeros(self.n_g)
        self.ubg = np.concatenate((np.zeros(self.n_eq), np.full(self.n_g - self.n_eq, np.inf)))

        # RTI Hessian: a convex (generalised Gauss-Newton) model of the Lagrangian's, the terms'
        # (``cost.gauss_newton_hessian``); the dynamics' second derivatives are dropped, and the
        # clearance rows' too (the slacks enter linearly).
        hess = gauss_newton_hessian(self.terms, s, squares)
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", self.n_g)
        self.gauss_newton_hessian = ca.Function(
            "mpc_hess_ggn", [s.w, s.p, lam_f, lam_g], [lam_f * hess], ["x", "p", "lam_f", "lam_g"], ["hess"]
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
        """Forget the warm start and the reference progress (a stop within an episode)."""
        self._warm = None
        self._expected = None

    def start_episode(self) -> None:
        """``reset``, and fresh RTI solver memory: osqp keeps its workspace (its step size rho among
        it) from one call to the next, so without this an episode's RTI steps differed in the last
        bits with what ran before it in the process (1e-14 within 30 ticks, a different command
        digest after a few hundred), and two farm workers disagreed on the same job. IPOPT builds
        its algorithm afresh on every call and the cost is a plain SX function: neither keeps
        anything between calls (a closed loop after two others repeats a fresh one's bit for bit)."""
        self.reset()
        if self._rti is not None:
            self._rti = self._rti.fresh()

    # -- numeric helpers -------------------------------------------------------------------

    def term_function(self, name: str) -> ca.Function:
        """(w, p) -> (J, H): the named cost term's value and RTI Hessian model (built on each call)."""
        for term in self.terms:
            if term.name == name:
                return term_function(term, self.symbols)
        raise KeyError(f"no cost term {name!r}; the terms are {[term.name for term in self.terms]}")

    def parameters(
        self,
        x0: FloatArray,
        reference: FloatArray,
        obstacles: FloatArray,
        u_prev: FloatArray,
        clearance_points: FloatArray | None = None,
    ) -> FloatArray:
        """The NLP parameter vector; ``obstacles`` is (N+1, M, 4) half-planes, or (M, 4) for every state;
        ``clearance_points`` is (kc, D, P, 2) returns per constrained state and disc (None: far away)."""
        planes = np.asarray(obstacles, dtype=np.float64)
        if planes.shape not in ((self.n + 1, self.m, 4), (self.m, 4)):
            raise MpcInputError(f"obstacles must be ({self.n + 1}, {self.m}, 4) or ({self.m}, 4), got {planes.shape}")
        per_state = np.broadcast_to(planes, (self.n + 1, self.m, 4))
        shape = (self.kc, len(self.discs), self.n_cp, 2)
        if clearance_points is None:
            clearance_points = np.full(shape, FAR_SENTINEL_M)
        cpoints = np.asarray(clearance_points, dtype=np.float64).reshape(-1)
        if cpoints.size != int(np.prod(shape)):
            raise MpcInputError(f"clearance points must be {shape}, got {np.asarray(clearance_points).shape}")
        return np.concatenate((x0, reference.reshape(-1), per_state.reshape(-1), u_prev, self._theta, cpoints))

    def split(self, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Decision vector -> states (N+1, 3), controls (N, 3) (the slacks follow the controls)."""
        k = NX * (self.n + 1)
        return w[:k].reshape(self.n + 1, NX), w[k : k + NU * self.n].reshape(self.n, NU)

    def speed_box(self, clearance: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Bounds (lbw, ubw) of the decision vector, the control box scaled by the predicted clearance.

        ``clearance`` (N+1,) is the footprint's least distance to any return at each warm-start
        state [m]; the control box is ``cost.SpeedBox``'s, the states are free, the slacks >= 0.
        """
        lower, upper = self.speed.controls(clearance)
        free = np.full(NX * (self.n + 1), np.inf)
        slack = np.full(self.kc, np.inf)
        return (
            np.concatenate((-free, lower.reshape(-1), np.zeros(self.kc))),
            np.concatenate((free, upper.reshape(-1), slack)),
        )

    def _initial_guess(self, x0: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Warm start shifted by one step, or (cold) standing still at x0.

        Standing still, not the reference: a reference that runs through a post is a guess deep
        inside the clearance constraint, from which IPOPT did not converge within its cap."""
        if self._warm is None:
            states, controls = np.tile(x0, (self.n + 1, 1)), np.zeros((self.n, NU))
            w = np.concatenate((states.reshape(-1), controls.reshape(-1), np.zeros(self.kc)))
            return w, np.zeros(self.n_w), np.zeros(self.n_g)
        w, lam_x, lam_g = self._warm
        blocks = ((NX, NX * (self.n + 1)), (NU, NU * self.n), (1, self.kc))  # (block, length) of each part
        w, lam_x = _shift_parts(w, blocks), _shift_parts(lam_x, blocks)
        w[:NX] = x0
        rows = len(self.discs) * self.n_cp
        return w, lam_x, _shift_parts(lam_g, ((NX, self.n_eq), (rows, self.n_g - self.n_eq)))

    # -- solve -----------------------------------------------------------------------------

    def prepare(self, x0: object, obstacle_points: object, movers: Movers | None = None) -> Preparation:
        """The part of a tick that needs no path (``solve`` does it first): the warm start shifted
        to ``x0``, the half-planes and clearance returns around its states, and the control box
        scaled by its clearance. Done ahead (while the planner still works on the tick), it takes
        the obstacle search off the critical path; see ``solve`` for the inputs."""
        prm = self.params
        try:
            pose = as_pose(x0)
            guess = self._initial_guess(pose)
            predicted = guess[0][: NX * (self.n + 1)].reshape(self.n + 1, NX)
            ahead = None if movers is None or movers.empty else movers.ahead(prm.mover_yield_s)
            times = np.arange(self.n + 1) * prm.dt
            obstacles = horizon_obstacles(
                obstacle_points, predicted[:, :2], self.m, prm.obstacle_radius_m, movers=ahead, times=times
            )
            clearance_points, clearance = self._clearance_inputs(obstacle_points, predicted, ahead)
        except ValueError as error:
            raise MpcInputError(str(error)) from None
        bounds = self.speed_box(clearance)
        guess = (self._into_box(guess[0], bounds), *guess[1:])
        return Preparation(pose, obstacle_points, movers, self._warm, guess, obstacles, clearance_points, bounds)

    def solve(
        self,
        x0: object,
        path: object,
        obstacle_points: object,
        u_prev: object = (0.0, 0.0, 0.0),
        reverse: bool = False,
        movers: Movers | None = None,
    ) -> MpcSolution:
        """One MPC tick. All inputs in the world frame: x0 (x, y, psi), path (K, 2), points (P, 2|3).

        ``u_prev`` is the command applied since the previous tick (the jerk term's u_{-1});
        ``reverse``: back along the path, facing away from it (``reference_trajectory``);
        ``movers``: moving returns (not among the points), which predicted state k sees where they
        will be at k * dt (``shared.moving``: constant velocity) in its half-planes, clearance
        returns and clearance, and also where they will be up to ``mover_yield_s`` later
        (``Movers.ahead``): the robot gives way to a crossing person rather than cutting in front
        of it (the robot cannot make it in time when the plant lags or the person is seen late,
        and then stood in the person's way). None, or no movers, is exactly the static problem.
        Never raises on solver failure: check ``success``.
        """
        return self.solve_prepared(self.prepare(x0, obstacle_points, movers), path, u_prev, reverse)

    def solve_prepared(
        self, prepared: Preparation, path: object, u_prev: object = (0.0, 0.0, 0.0), reverse: bool = False
    ) -> MpcSolution:
        """``solve`` on a ``prepare``d tick. A preparation made from another warm start than the one
        held now (a solve or reset came between) is made again from its inputs."""
        if prepared.warm is not self._warm:
            prepared = self.prepare(prepared.pose, prepared.obstacle_points, prepared.movers)
        prm = self.params
        pose = prepared.pose
        try:
            s0 = None
            if self._expected is not None:
                s0 = advancing_start(path, pose[:2], self._expected, prm.ref_max_lead_m)
            reference = reference_trajectory(path, pose, prm.v_ref, self.n, prm.dt, s0=s0, reverse=reverse)
        except ValueError as error:
            raise MpcInputError(str(error)) from None
        self._expected = reference[1, :2].copy()
        u_last = np.asarray(u_prev, dtype=np.float64).reshape(-1)
        if u_last.shape != (NU,) or not np.all(np.isfinite(u_last)):
            raise MpcInputError(f"u_prev must be 3 finite numbers, got {np.asarray(u_prev).tolist()!r}")
        p = self.parameters(pose, reference, prepared.obstacles, u_last, prepared.clearance_points)
        guess, bounds = prepared.guess, prepared.bounds

        if self._rti is not None and self._warm is not None:
            result, elapsed, status = self._rti_step(guess, p, bounds)
            iterations = 1
            if result is None:
                result, more_ms, iterations_ipopt, ipopt_status = self._ipopt_solve(guess, p, bounds)
                elapsed += more_ms
                iterations += iterations_ipopt
                status = f"rti->ipopt:{status}:{ipopt_status}"
                success = ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
            else:
                success = True
        else:
            result, elapsed, iterations, status = self._ipopt_solve(guess, p, bounds)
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

    def _into_box(self, w: FloatArray, bounds: tuple[FloatArray, FloatArray]) -> FloatArray:
        """The guess with its controls clipped into this tick's box and its states rolled out again
        when any was outside (a box that shrank with the clearance would otherwise start the RTI
        step from an inconsistent point, whose large step failed the residual check)."""
        clipped = np.clip(w, bounds[0], bounds[1])
        if np.array_equal(clipped, w):
            return w
        states, controls = self.split(clipped)
        nx = NX * (self.n + 1)
        clipped[:nx] = _rollout(states[0], controls, self.params.dt).reshape(-1)
        return clipped

    def _clearance_inputs(
        self, obstacle_points: object, predicted: FloatArray, movers: Movers | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Returns (kc, D, P, 2) near each disc of the warm-start states 1..kc, and the footprint
        clearance (N+1,) of the warm-start states 0..kc (inf past kc: the full box there, since
        a tail capped like state kc turned the far plan from side to side between ticks).

        The returns are the points of the greedy half-plane cover (``horizon_obstacles``) around the
        disc's warm-start centre: the nearest one, then the nearest not behind its plane, and so on,
        so that a disc between two posts sees both, and one beside a wall sees it once. ``movers``
        are seen by state k where they will be at k * dt."""
        cloud = np.asarray(obstacle_points, dtype=np.float64)
        cloud = cloud.reshape(-1, cloud.shape[-1]) if cloud.size else np.empty((0, 2))
        xy = finite_rows(cloud[:, :2])
        reach = float(np.max(np.hypot(*(predicted[: self.kc + 1, :2] - predicted[0, :2]).T)))
        near = np.compress(
            np.hypot(*(xy - predicted[0, :2]).T) <= reach + self.footprint.circumscribed_radius_m + 1.0, xy, axis=0
        )
        near = near[first_per_cell(near, CLEARANCE_VOXEL_M)]
        states = predicted[1 : self.kc + 1]
        c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
        dx, dy = self.discs[:, 0], self.discs[:, 1]
        cx = states[:, None, 0] + c[:, None] * dx - s[:, None] * dy
        cy = states[:, None, 1] + s[:, None] * dx + c[:, None] * dy
        centres = np.stack((cx, cy), axis=-1).reshape(-1, 2)  # (kc * D, 2)
        times = np.repeat(np.arange(1, self.kc + 1) * self.params.dt, len(self.discs))
        planes = horizon_obstacles(
            near, centres, self.n_cp, CLEARANCE_SEARCH_M, voxel_m=CLEARANCE_VOXEL_M, movers=movers, times=times
        )
        points = planes[..., :2].reshape(self.kc, len(self.discs), self.n_cp, 2)
        clearance = np.full(self.n + 1, np.inf)
        clearance[: self.kc + 1] = self.footprint.clearances(predicted[: self.kc + 1], near)
        if movers is not None:
            ahead = movers.at(np.arange(self.kc + 1) * self.params.dt)  # (kc + 1, Q, 2)
            moving = self.footprint.paired_clearance_matrix(predicted[: self.kc + 1], ahead).min(axis=1)
            clearance[: self.kc + 1] = np.minimum(clearance[: self.kc + 1], moving)
        return points, clearance

    def _ipopt_solve(
        self, guess: tuple[FloatArray, ...], p: FloatArray, bounds: tuple[FloatArray, FloatArray]
    ) -> tuple[dict[str, FloatArray], float, int, str]:
        w0, lam_x0, lam_g0 = guess
        lbw, ubw = bounds
        start = time.perf_counter()
        result = self._ipopt(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=p, lbx=lbw, ubx=ubw, lbg=self.lbg, ubg=self.ubg)
        elapsed = (time.perf_counter() - start) * 1e3
        stats = self._ipopt.stats()
        return result, elapsed, int(stats.get("iter_count", 0)), str(stats.get("return_status", "unknown"))

    def _rti_step(
        self, guess: tuple[FloatArray, ...], p: FloatArray, bounds: tuple[FloatArray, FloatArray]
    ) -> tuple[dict[str, FloatArray] | None, float, str]:
        """One SQP step (a second one when the first leaves a residual, e.g. after a large turn the
        clearance asked for); the result, or ``None`` with the reason when the step is poor."""
        assert self._rti is not None
        w0 = guess[0]
        lbw, ubw = bounds
        elapsed = 0.0
        for attempt in range(RTI_STEPS):
            start = time.perf_counter()
            w_in, lam_x0, lam_g0 = guess
            result = self._rti(x0=w_in, lam_x0=lam_x0, lam_g0=lam_g0, p=p, lbx=lbw, ubx=ubw, lbg=self.lbg, ubg=self.ubg)
            elapsed += (time.perf_counter() - start) * 1e3
            w, g, cost = result["x"], result["g"], float(result["f"][0])
            stats = self._rti.stats()
            status = str(stats.get("return_status", "unknown"))
            if status not in ("Maximum_Iterations_Exceeded", "Solve_Succeeded"):
                return None, elapsed, f"qp:{status}"
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(g)) and math.isfinite(cost)):
                return None, elapsed, "non-finite"
            if float(np.max(np.abs(g[: self.n_eq]))) <= RTI_MAX_RESIDUAL:
                break
            if attempt == RTI_STEPS - 1:
                return None, elapsed, "residual"
            guess = (w, result["lam_x"], result["lam_g"])
        guess_cost = float(self._cost(w=w0, p=p)["J"][0])
        if cost > RTI_COST_JUMP * guess_cost + RTI_COST_SLACK:
            return None, elapsed, "cost-jump"
        return result, elapsed, "rti"


def _shift(values: FloatArray, block: int) -> FloatArray:
    """Drop the first ``block`` entries and repeat the last block (a one-step receding shift)."""
    return np.concatenate((values[block:], values[-block:]))


def _shift_parts(values: FloatArray, parts: tuple[tuple[int, int], ...]) -> FloatArray:
    """``_shift`` applied to consecutive parts of ``values``, each given as (block, length)."""
    out, start = [], 0
    for block, length in parts:
        out.append(_shift(values[start : start + length], block) if length else values[start:start])
        start += length
    return np.concatenate(out)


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
