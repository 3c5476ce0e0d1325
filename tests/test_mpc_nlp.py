"""MPC NLP (eqs. 11-15): cost, and each cost term with its RTI Hessian model, against numpy
transcriptions; the terms against the single cost block they replaced; gradient against finite
differences, bounds, obstacle clearance in closed loop, yaw wrap, failure policy, RTI against IPOPT."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from services.mpc import nlp
from services.mpc.bench import integrate
from services.mpc.cost import SLACK_QUADRATIC
from services.mpc.nlp import MpcController, MpcInputError, MpcPolicy, MpcSolution
from shared.footprint import Footprint
from shared.moving import Movers
from shared.params import TUNABLE_NAMES, MpcParams, RobotLimits

N = 20  # a shorter horizon keeps the tests quick; the structure is the same
LIMITS = RobotLimits()
STRAIGHT = np.stack((np.linspace(0.0, 10.0, 51), np.zeros(51)), axis=1)


def disc(cx: float, cy: float, radius: float = 0.2, n: int = 8) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.stack((cx + radius * np.cos(a), cy + radius * np.sin(a)), axis=1)


@pytest.fixture(scope="module")
def ipopt() -> MpcController:
    return MpcController(MpcParams(horizon=N), LIMITS)


@pytest.fixture(scope="module")
def rti() -> MpcController:
    return MpcController(MpcParams(horizon=N, solver="rti"), LIMITS)


def unpack(p: np.ndarray, n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """The documented parameter layout: x0, ref (N+1, 3), half-planes (N+1, M, 4), u_prev, theta
    (then the clearance points, see ``clearance_points``)."""
    sizes = np.cumsum([3, 3 * (n + 1), 4 * m * (n + 1), 3, len(TUNABLE_NAMES)])
    x0, ref, planes, u_prev, theta, _ = np.split(p, sizes)
    return x0, ref.reshape(n + 1, 3), planes.reshape(n + 1, m, 4), u_prev, dict(zip(TUNABLE_NAMES, theta, strict=True))


def clearance_points(controller: MpcController, p: np.ndarray) -> np.ndarray:
    """The clearance returns (kc, D, P, 2) at the end of the parameter vector."""
    shape = (controller.kc, len(controller.discs), controller.n_cp, 2)
    return p[-int(np.prod(shape)) :].reshape(shape)


def split_w(w: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decision vector: states (N+1, 3), controls (N, 3), then one clearance slack per constrained state."""
    k = 3 * (n + 1)
    return w[:k].reshape(n + 1, 3), w[k : k + 3 * n].reshape(n, 3), w[k + 3 * n :]


def numpy_cost(w: np.ndarray, p: np.ndarray, n: int, m: int) -> float:
    """Eqs. 12-14 written out independently of the CasADi build, with the half-plane barrier:
    the logistic W / (1 + exp(alpha (d - r))) of the signed distance d = n'(x - p) to each plane."""
    xs, us, slack = split_w(w, n)
    _, ref, planes, u_prev, theta = unpack(p, n, m)
    q = np.array([theta["Q_x"], theta["Q_y"]])
    r = np.array([theta["R_vx"], theta["R_vy"], theta["R_omega"]])

    def stage(k: int, weight: float) -> float:
        e = xs[k] - ref[k]
        d = np.sum((xs[k, :2] - planes[k, :, :2]) * planes[k, :, 2:], axis=1)
        barrier = np.sum(theta["W_obs"] / (1.0 + np.exp(theta["alpha_obs"] * (d - theta["r_obs"]))))
        return weight * (q @ e[:2] ** 2 + theta["Q_psi"] * 2 * (1 - math.cos(e[2]))) + barrier

    total = stage(n, theta["Q_T"])
    for k in range(n):
        du = us[k] - (u_prev if k == 0 else us[k - 1])
        total += stage(k, 1.0) + r @ us[k] ** 2 + theta["R_jerk"] * du @ du
    total += MpcParams().clearance_penalty * np.sum(slack) + SLACK_QUADRATIC * np.sum(slack**2)
    return float(total)


def random_planes(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Half-planes (..., 4): points in [-1, 1]^2 with random unit normals."""
    angle = rng.uniform(-math.pi, math.pi, size=shape)
    return np.concatenate((rng.uniform(-1.0, 1.0, size=(*shape, 2)), np.stack((np.cos(angle), np.sin(angle)), -1)), -1)


def random_point(controller: MpcController, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n, m = controller.n, controller.m
    w = rng.normal(scale=0.5, size=controller.n_w)
    ref = rng.normal(scale=0.5, size=(n + 1, 3))
    planes = random_planes(rng, (n + 1, m))  # a different set for every state
    p = controller.parameters(rng.normal(size=3), ref, planes, rng.normal(size=3))
    return w, p


def test_cost_matches_the_numpy_transcription(ipopt: MpcController) -> None:
    for seed in range(3):
        w, p = random_point(ipopt, seed)
        assert float(ipopt.objective(w, p)) == pytest.approx(numpy_cost(w, p, ipopt.n, ipopt.m), rel=1e-10)


def numpy_terms(w: np.ndarray, p: np.ndarray, n: int, m: int) -> dict[str, tuple[float, np.ndarray]]:
    """Each cost term's value and RTI Hessian model (n_w x n_w), written out in numpy: the squares'
    exact Hessians, the yaw's Gauss-Newton 2 Q cos^2(e/2) and the barrier's sum_j max(b''(d_j), 0) n_j n_j'
    with b the logistic W / (1 + exp(alpha (d - r)))."""
    xs, us, slack = split_w(w, n)
    _, ref, planes, u_prev, th = unpack(p, n, m)
    n_w = len(w)
    e = xs - ref
    yaw_cost = 2 * (1 - np.cos(e[:, 2]))
    yaw_curv = 2 * np.cos(e[:, 2] / 2) ** 2  # 2 J^2 of the residual r = 2 sin(e/2), J = cos(e/2)
    pos = th["Q_x"] * e[:, 0] ** 2 + th["Q_y"] * e[:, 1] ** 2

    def state_diagonal(scale: np.ndarray, entries: tuple[float, float, float]) -> np.ndarray:
        hess = np.zeros((n_w, n_w))
        for k in range(n + 1):
            for c in range(3):
                hess[3 * k + c, 3 * k + c] = scale[k] * entries[c] * (yaw_curv[k] if c == 2 else 1.0)
        return hess

    stage = np.r_[np.ones(n), 0.0]
    last = np.r_[np.zeros(n), 1.0]
    diag = (2 * th["Q_x"], 2 * th["Q_y"], th["Q_psi"])
    terms = {
        "tracking": (float(stage @ (pos + th["Q_psi"] * yaw_cost)), state_diagonal(stage, diag)),
        "terminal": (th["Q_T"] * float(last @ (pos + th["Q_psi"] * yaw_cost)), state_diagonal(th["Q_T"] * last, diag)),
    }
    d = np.sum((xs[:, None, :2] - planes[:, :, :2]) * planes[:, :, 2:], axis=2)  # (N+1, M)
    z = np.exp(th["alpha_obs"] * (d - th["r_obs"]))
    second = th["W_obs"] * th["alpha_obs"] ** 2 * z * (z - 1) / (1 + z) ** 3
    barrier_hess = np.zeros((n_w, n_w))
    for k in range(n + 1):
        normals = planes[k, :, 2:]
        barrier_hess[3 * k : 3 * k + 2, 3 * k : 3 * k + 2] = (np.maximum(second[k], 0) * normals.T) @ normals
    terms["barrier"] = (float(np.sum(th["W_obs"] / (1 + z))), barrier_hess)
    u0 = 3 * (n + 1)
    r = np.array([th["R_vx"], th["R_vy"], th["R_omega"]])
    effort_hess = np.zeros((n_w, n_w))
    effort_hess[u0 : u0 + 3 * n, u0 : u0 + 3 * n] = np.diag(np.tile(2 * r, n))
    terms["effort"] = (float(np.sum(us**2 @ r)), effort_hess)
    difference = np.eye(n) - np.eye(n, k=-1)  # (D u)_k = u_k - u_{k-1}, u_{-1} a parameter
    du = np.diff(np.vstack((u_prev, us)), axis=0)
    jerk_hess = np.zeros((n_w, n_w))
    jerk_hess[u0 : u0 + 3 * n, u0 : u0 + 3 * n] = 2 * th["R_jerk"] * np.kron(difference.T @ difference, np.eye(3))
    terms["jerk"] = (th["R_jerk"] * float(np.sum(du**2)), jerk_hess)
    slack_hess = np.zeros((n_w, n_w))
    s0 = u0 + 3 * n
    slack_hess[s0:, s0:] = np.diag(np.full(len(slack), 2 * SLACK_QUADRATIC))
    penalty = MpcParams().clearance_penalty
    terms["clearance"] = (float(penalty * np.sum(slack) + SLACK_QUADRATIC * np.sum(slack**2)), slack_hess)
    return terms


def test_each_cost_term_matches_its_numpy_transcription(ipopt: MpcController) -> None:
    assert [term.name for term in ipopt.terms] == ["tracking", "terminal", "barrier", "effort", "jerk", "clearance"]
    owned = [name for term in ipopt.terms for name in term.weights]
    assert sorted(owned) == sorted(TUNABLE_NAMES)  # every tuned weight belongs to exactly one term
    functions = {term.name: ipopt.term_function(term.name) for term in ipopt.terms}
    for seed in range(2):
        w, p = random_point(ipopt, 30 + seed)
        w[-ipopt.kc :] = np.abs(w[-ipopt.kc :])  # slacks are >= 0
        expected = numpy_terms(w, p, ipopt.n, ipopt.m)
        total = 0.0
        for name, function in functions.items():
            cost, hess = function(w, p)
            assert float(cost) == pytest.approx(expected[name][0], rel=1e-10), name
            np.testing.assert_allclose(np.asarray(hess), expected[name][1], rtol=1e-10, atol=1e-9, err_msg=name)
            total += float(cost)
        assert float(ipopt.objective(w, p)) == pytest.approx(total, rel=1e-12)
    with pytest.raises(KeyError, match="tracking"):
        ipopt.term_function("footprint")


def single_block(controller: MpcController) -> tuple[ca.Function, ca.Function]:
    """The cost and its RTI Hessian model as one block (services/mpc/nlp.py before the named terms),
    on fresh symbols in the documented layout: (w, p) -> J and (w, p) -> H."""
    n, m, kc = controller.n, controller.m, controller.kc
    w, p = ca.SX.sym("w", controller.n_w), ca.SX.sym("p", controller.n_p)
    xs = ca.reshape(w[: 3 * (n + 1)], 3, n + 1)
    us = ca.reshape(w[3 * (n + 1) : 3 * (n + 1) + 3 * n], 3, n)
    slack = w[3 * (n + 1) + 3 * n :]
    sizes = np.cumsum([0, 3, 3 * (n + 1), 4 * m * (n + 1), 3, len(TUNABLE_NAMES)])
    ref = ca.reshape(p[int(sizes[1]) : int(sizes[2])], 3, n + 1)
    obs = ca.reshape(p[int(sizes[2]) : int(sizes[3])], 4, m * (n + 1))
    u_prev = p[int(sizes[3]) : int(sizes[4])]
    th = dict(zip(TUNABLE_NAMES, ca.vertsplit(p[int(sizes[4]) : int(sizes[5])]), strict=True))

    def barrier(position: ca.SX, planes: ca.SX) -> ca.SX:
        d = (position[0] - planes[0, :]) * planes[2, :] + (position[1] - planes[1, :]) * planes[3, :]
        return ca.sum2(th["W_obs"] / 2 * (1 - ca.tanh(th["alpha_obs"] / 2 * (d - th["r_obs"]))))

    def barrier_curvature(position: ca.SX, planes: ca.SX) -> ca.SX:
        block = ca.SX.zeros(2, 2)
        w_obs, alpha, r = th["W_obs"], th["alpha_obs"], th["r_obs"]
        for j in range(planes.shape[1]):
            normal = planes[2:4, j]
            z = alpha / 2 * (ca.dot(position - planes[0:2, j], normal) - r)
            block += ca.fmax(w_obs * alpha**2 / 4 * (1 - ca.tanh(z) ** 2) * ca.tanh(z), 0) * (normal @ normal.T)
        return block

    stage_weight = [1.0] * n + [th["Q_T"]]
    quadratic = ca.SX(0)
    for k in range(n + 1):
        e = xs[:2, k] - ref[:2, k]
        quadratic += stage_weight[k] * (th["Q_x"] * e[0] ** 2 + th["Q_y"] * e[1] ** 2)
    for k in range(n):
        du = us[:, k] - (u_prev if k == 0 else us[:, k - 1])
        quadratic += th["R_vx"] * us[0, k] ** 2 + th["R_vy"] * us[1, k] ** 2 + th["R_omega"] * us[2, k] ** 2
        quadratic += th["R_jerk"] * ca.sumsqr(du)
    quadratic += SLACK_QUADRATIC * ca.sumsqr(slack)
    yaw_error = [xs[2, k] - ref[2, k] for k in range(n + 1)]
    cost = quadratic
    for k in range(n + 1):
        cost += stage_weight[k] * th["Q_psi"] * 2 * (1 - ca.cos(yaw_error[k]))
        cost += barrier(xs[:2, k], obs[:, k * m : (k + 1) * m])
    cost += controller.params.clearance_penalty * ca.sum1(slack)
    hess = ca.hessian(quadratic, w)[0]
    for k in range(n + 1):
        i = 3 * k
        hess[i + 2, i + 2] += stage_weight[k] * th["Q_psi"] * 2 * ca.cos(yaw_error[k] / 2) ** 2
        hess[i : i + 2, i : i + 2] += barrier_curvature(xs[:2, k], obs[:, k * m : (k + 1) * m])
    assert kc == slack.shape[0]
    return ca.Function("J_old", [w, p], [cost]), ca.Function("H_old", [w, p], [hess])


def test_the_terms_sum_to_the_single_block_they_replaced_bit_for_bit(rti: MpcController) -> None:
    """Same cost, gradient, exact Hessian and RTI model to the last bit (the summation order is the
    old block's, see ``services.mpc.cost``), so closed-loop trajectories and digests stay the same.
    A deliberate change of the cost changes this transcription with it."""
    cost_old, hess_old = single_block(rti)
    w_sym, p_sym = ca.SX.sym("w", rti.n_w), ca.SX.sym("p", rti.n_p)

    def derivatives(cost: ca.Function) -> ca.Function:
        j = cost(w_sym, p_sym)
        return ca.Function("d", [w_sym, p_sym], [j, ca.gradient(j, w_sym), ca.hessian(j, w_sym)[0]])

    old, new = derivatives(cost_old), derivatives(rti.objective)
    lam_g = np.zeros(rti.n_g)
    for seed in range(4):
        w, p = random_point(rti, 40 + seed)
        for got, want in zip(new(w, p), old(w, p), strict=True):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        model, model_old = rti.gauss_newton_hessian(w, p, 1.0, lam_g), hess_old(w, p)
        assert model.sparsity() == model_old.sparsity()
        np.testing.assert_array_equal(np.asarray(model), np.asarray(model_old))


def test_parameters_lay_out_per_state_planes_and_broadcast_one_set(ipopt: MpcController) -> None:
    rng = np.random.default_rng(4)
    n, m = ipopt.n, ipopt.m
    x0, ref, u_prev = rng.normal(size=3), rng.normal(size=(n + 1, 3)), rng.normal(size=3)
    planes = random_planes(rng, (n + 1, m))
    got = unpack(ipopt.parameters(x0, ref, planes, u_prev), n, m)
    np.testing.assert_array_equal(got[0], x0)
    np.testing.assert_array_equal(got[1], ref)
    np.testing.assert_array_equal(got[2], planes)
    np.testing.assert_array_equal(got[3], u_prev)
    assert got[4] == MpcParams(horizon=N).theta()
    shared = ipopt.parameters(x0, ref, planes[3], u_prev)  # (M, 4): the same planes for every state
    np.testing.assert_array_equal(unpack(shared, n, m)[2], np.broadcast_to(planes[3], (n + 1, m, 4)))
    # Only state k's planes act on state k: moving state 0's planes changes stage 0 alone.
    w = rng.normal(scale=0.5, size=ipopt.n_w)
    moved = planes.copy()
    moved[0, :, :2] += 0.3
    p_moved = ipopt.parameters(x0, ref, moved, u_prev)
    assert float(ipopt.objective(w, p_moved)) == pytest.approx(numpy_cost(w, p_moved, n, m), rel=1e-10)
    with pytest.raises(MpcInputError, match="obstacles"):
        ipopt.parameters(x0, ref, np.zeros((m, 2)), u_prev)


def test_gradient_matches_central_finite_differences(ipopt: MpcController) -> None:
    w_sym = ca.SX.sym("w", ipopt.n_w)
    p_sym = ca.SX.sym("p", ipopt.n_p)
    grad = ca.Function("g", [w_sym, p_sym], [ca.gradient(ipopt.objective(w_sym, p_sym), w_sym)])
    w, p = random_point(ipopt, 7)
    analytic = np.asarray(grad(w, p)).reshape(-1)
    h = 1e-6
    n, m = ipopt.n, ipopt.m
    numeric = np.array(
        [(numpy_cost(w + h * e, p, n, m) - numpy_cost(w - h * e, p, n, m)) / (2 * h) for e in np.eye(len(w))]
    )
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-4)


def planes_at(states: np.ndarray, m: int, offset_m: float) -> np.ndarray:
    """M half-planes (N+1, M, 4) per state, each ``offset_m`` from the state along its own normal."""
    angle = np.linspace(0.0, 2.0 * math.pi, m, endpoint=False)
    normal = np.stack((np.cos(angle), np.sin(angle)), axis=1)
    point = states[:, None, :2] - offset_m * normal[None, :, :]
    return np.concatenate((point, np.broadcast_to(normal, point.shape)), axis=-1)


def test_gauss_newton_hessian_is_psd_and_exact_where_the_barrier_is_convex(rti: MpcController) -> None:
    w, p = random_point(rti, 11)
    lam_g = np.zeros(rti.n_g)
    hess = np.asarray(rti.gauss_newton_hessian(w, p, 1.0, lam_g))
    assert np.min(np.linalg.eigvalsh(hess)) > -1e-8
    # Zero yaw error and planes beyond r_obs: b'' > 0 everywhere, so the model is the exact Hessian
    # of the cost (the dynamics' curvature is not part of it: lam_g = 0).
    states, _ = rti.split(w)
    ref = states.copy()
    ref[:, :2] += 0.3
    w_sym, p_sym = ca.SX.sym("w", rti.n_w), ca.SX.sym("p", rti.n_p)
    exact = ca.Function("h", [w_sym, p_sym], [ca.hessian(rti.objective(w_sym, p_sym), w_sym)[0]])
    r_obs = MpcParams().r_obs

    def model_and_exact(offset_m: float) -> tuple[np.ndarray, np.ndarray]:
        p_at = rti.parameters(states[0], ref, planes_at(states, rti.m, offset_m), np.zeros(3))
        return np.asarray(rti.gauss_newton_hessian(w, p_at, 1.0, lam_g)), np.asarray(exact(w, p_at))

    model, exact_far = model_and_exact(r_obs + 0.3)
    np.testing.assert_allclose(model, exact_far, atol=1e-9)
    sentinel, exact_sentinel = model_and_exact(1e3)
    assert np.max(np.abs(exact_far - exact_sentinel)) > 1.0  # the barrier's curvature is really in it
    # Planes inside r_obs: b'' < 0, clipped to zero; the model is the barrier-free Hessian.
    model_near, exact_near = model_and_exact(r_obs - 0.3)
    np.testing.assert_allclose(model_near, exact_sentinel, atol=1e-9)
    assert np.min(np.linalg.eigvalsh(exact_near)) < -1.0 < np.min(np.linalg.eigvalsh(model_near))


def test_controls_respect_the_bounds(ipopt: MpcController) -> None:
    ipopt.reset()
    far = np.array([[0.0, 0.0], [0.0, 30.0]])  # reference runs off sideways and turned
    sol = ipopt.solve((0.0, 0.0, 0.0), far, np.empty((0, 2)), (0.0, 0.0, 0.0))
    assert sol.success, sol.status
    lower = np.array([LIMITS.vx_min, -LIMITS.vy_max, -LIMITS.omega_max])
    upper = np.array([LIMITS.vx_max, LIMITS.vy_max, LIMITS.omega_max])
    assert np.all(sol.controls >= lower - 1e-7) and np.all(sol.controls <= upper + 1e-7)
    assert np.max(np.abs(sol.controls[:, 1])) > 0.99 * LIMITS.vy_max  # the bound is active
    # The plan obeys the model (eq. 11).
    for k in range(N):
        np.testing.assert_allclose(sol.states[k + 1], model_step(sol.states[k], sol.controls[k], 0.1), atol=1e-6)


def model_step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    c, s = math.cos(x[2]), math.sin(x[2])
    return x + dt * np.array([u[0] * c - u[1] * s, u[0] * s + u[1] * c, u[2]])


def closed_loop(controller: MpcController, obstacles: np.ndarray, ticks: int) -> tuple[np.ndarray, list[MpcSolution]]:
    controller.reset()
    pose, u = np.zeros(3), np.zeros(3)
    trace, solutions = [], []
    for _ in range(ticks):
        sol = controller.solve(pose, STRAIGHT, obstacles, u)
        solutions.append(sol)
        u = sol.controls[0] if sol.success else np.zeros(3)
        pose = integrate(pose, u, 0.1)
        trace.append(pose.copy())
    return np.array(trace), solutions


def test_closed_loop_passes_an_obstacle_beside_the_path_with_clearance(ipopt: MpcController) -> None:
    # 0.3 m beside the path, as A* paths pass obstacles (the planner never routes through one; an
    # obstacle dead on the path is the planner's to route around, see services/mpc/reference.py).
    obstacle = disc(2.5, 0.3)
    trace, solutions = closed_loop(ipopt, obstacle, ticks=90)
    assert all(s.success for s in solutions)
    clearance = min(np.min(np.hypot(*(obstacle - p[:2]).T)) for p in trace)
    assert clearance > 0.35
    assert trace[-1, 0] > 4.0  # it got past, it did not stop in front


@pytest.mark.parametrize(("obstacle", "tolerance_m"), [(np.empty((0, 2)), 1e-3), (disc(2.5, 0.3), 0.02)])
def test_rti_stays_close_to_ipopt_in_closed_loop(obstacle: np.ndarray, tolerance_m: float) -> None:
    # Full horizon: the paper's N = 50 (RTI tracks IPOPT less closely with short horizons).
    ipopt50 = MpcController(MpcParams(), LIMITS)
    rti50 = MpcController(MpcParams(solver="rti"), LIMITS)
    reference, _ = closed_loop(ipopt50, obstacle, ticks=60)
    trace, solutions = closed_loop(rti50, obstacle, ticks=60)
    assert sum(s.status == "rti" for s in solutions) >= 55  # really one SQP step per tick
    assert np.mean(np.hypot(*(trace[:, :2] - reference[:, :2]).T)) < tolerance_m


@pytest.mark.parametrize("surprise", ["pop-up obstacle", "pose jump"])
def test_rti_falls_back_to_ipopt_on_a_poor_step(rti: MpcController, surprise: str) -> None:
    rti.reset()
    pose, u = np.zeros(3), np.zeros(3)
    for _ in range(10):
        sol = rti.solve(pose, STRAIGHT, np.empty((0, 2)), u)
        u = sol.controls[0]
        pose = integrate(pose, u, 0.1)
    if surprise == "pop-up obstacle":  # close beside the predicted path: one SQP step cannot absorb it
        sol = rti.solve(pose, STRAIGHT, disc(pose[0] + 1.2, 0.5), u)
    else:  # relocalisation: the pose is 1.5 m and 1 rad off the warm start
        sol = rti.solve(pose + np.array([0.0, 1.5, 1.0]), STRAIGHT, np.empty((0, 2)), u)
    if surprise == "pop-up obstacle":  # a second SQP step may absorb it (RTI_STEPS), else IPOPT does
        assert sol.success and sol.status in ("rti", "rti->ipopt:residual:Solve_Succeeded"), sol.status
    else:
        assert sol.success and sol.status.startswith("rti->ipopt:residual"), sol.status


def test_yaw_error_is_wrapped_near_pi(ipopt: MpcController) -> None:
    ipopt.reset()
    # Path heading +pi (towards -x), robot yaw -pi + 0.05: a 0.05 rad error, not 2*pi - 0.05.
    path = np.array([[0.0, 0.0], [-5.0, 0.0]])
    sol = ipopt.solve((0.0, 0.0, -math.pi + 0.05), path, np.empty((0, 2)))
    assert sol.success
    assert abs(sol.states[-1, 2] - sol.states[0, 2]) < 0.2
    assert sol.states[-1, 0] < -0.5  # it drives along the path


def test_solver_failure_is_reported_not_raised() -> None:
    controller = MpcController(MpcParams(horizon=N, max_iter=1), LIMITS)
    sol = controller.solve((0.0, 0.0, 0.0), STRAIGHT, disc(1.0, 0.0))
    assert not sol.success and "Maximum" in sol.status


def test_set_weights_changes_the_cost_without_rebuild(ipopt: MpcController) -> None:
    w, p = random_point(ipopt, 5)
    x0, ref, planes, u_prev, _ = unpack(p, N, ipopt.m)
    ipopt.set_weights({"Q_x": 400.0, "r_obs": 0.8})
    try:
        p_new = ipopt.parameters(x0, ref, planes, u_prev)
        assert float(ipopt.objective(w, p_new)) == pytest.approx(numpy_cost(w, p_new, N, ipopt.m), rel=1e-10)
        assert unpack(p_new, N, ipopt.m)[4]["Q_x"] == 400.0
        with pytest.raises(MpcInputError, match="bounds"):
            ipopt.set_weights({"Q_x": 1e6})
        with pytest.raises(MpcInputError, match="unknown"):
            ipopt.set_weights({"Q_z": 1.0})
    finally:
        ipopt.set_weights({"Q_x": MpcParams().Q_x, "r_obs": MpcParams().r_obs})


def test_infinite_limits_or_penalty_are_refused_at_build() -> None:
    """Params files refuse inf at load; the controller also refuses it from code that skipped validation."""
    with pytest.raises(MpcInputError, match=r"limits.vx_max = inf"):
        MpcController(MpcParams(horizon=N), LIMITS.model_copy(update={"vx_max": math.inf}))
    with pytest.raises(MpcInputError, match=r"mpc.clearance_penalty = inf"):
        MpcController(MpcParams(horizon=N).model_copy(update={"clearance_penalty": math.inf}), LIMITS)


def test_bad_input_raises_mpc_input_error(ipopt: MpcController) -> None:
    with pytest.raises(MpcInputError, match="x0"):
        ipopt.solve((0.0, 0.0), STRAIGHT, np.empty((0, 2)))
    with pytest.raises(MpcInputError, match="u_prev"):
        ipopt.solve((0.0, 0.0, 0.0), STRAIGHT, np.empty((0, 2)), (0.0, math.nan, 0.0))
    with pytest.raises(MpcInputError, match="shape"):
        ipopt.solve((0.0, 0.0, 0.0), STRAIGHT, np.zeros((3, 5)))


def fake_solution(success: bool, n: int = 10) -> MpcSolution:
    states = np.stack((np.arange(n + 1) * 0.1, np.zeros(n + 1), np.zeros(n + 1)), axis=1)
    controls = np.tile([1.0, 0.0, 0.0], (n, 1))
    return MpcSolution(states, controls, 1.0, 1, "x", 0.0, success, states.copy())


def test_failure_policy_holds_then_stops_then_recovers() -> None:
    policy = MpcPolicy(hold_s=0.5, dt=0.1)
    assert policy.update(fake_solution(False), 0.0) is None and policy.state == "idle"
    first = policy.update(fake_solution(True), 1.0)
    assert first is not None and policy.state == "ok"
    held = policy.update(fake_solution(False), 1.25)
    assert held is not None and policy.state == "holding" and held.stamp_s == 1.25
    np.testing.assert_allclose(held.states[0], [0.25, 0.0, 0.0])  # the old plan 0.25 s on, at 1 m/s
    assert policy.update(fake_solution(False), 1.45) is not None
    assert policy.update(fake_solution(False), 1.55) is None and policy.state == "stopped"
    assert policy.update(fake_solution(False), 9.0) is None
    again = policy.update(fake_solution(True), 9.1)
    assert again is not None and policy.state == "ok" and again.stamp_s == 9.1
    policy.reset()
    assert policy.update(fake_solution(False), 9.2) is None


def test_clearance_rows_match_a_numpy_transcription(ipopt: MpcController) -> None:
    """Each row is |c - q| - (disc radius + margin) + s_k for disc centre c of state k and its return q."""
    rng = np.random.default_rng(21)
    w, p = random_point(ipopt, 21)
    points = rng.uniform(-1.0, 1.0, size=(ipopt.kc, len(ipopt.discs), ipopt.n_cp, 2))
    x0, ref, planes, u_prev, _ = unpack(p, ipopt.n, ipopt.m)
    p = ipopt.parameters(x0, ref, planes, u_prev, points)
    np.testing.assert_array_equal(clearance_points(ipopt, p), points)
    xs, _, slack = split_w(w, ipopt.n)
    footprint = Footprint()
    _, radius = footprint.covering_discs(len(ipopt.discs))
    expected = []
    for k in range(ipopt.kc):
        x, y, yaw = xs[k + 1]
        rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        for i, centre_body in enumerate(ipopt.discs):
            centre = np.array([x, y]) + rotation @ centre_body
            distance = np.sqrt(np.sum((points[k, i] - centre) ** 2, axis=1) + 1e-6)
            expected.extend(distance - radius - footprint.margin_m + slack[k])
    got = np.asarray(ipopt.constraints(w, p)).reshape(-1)[ipopt.n_eq :]
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_speed_box_shrinks_with_clearance(ipopt: MpcController) -> None:
    prm, margin = MpcParams(), Footprint().margin_m
    clearance = np.full(ipopt.n + 1, np.inf)
    clearance[3] = margin  # tight at state 3: controls 2 and 3 are capped
    clearance[6] = 0.5 * (margin + prm.slow_clearance_m)  # half way at state 6
    lower, upper = ipopt.speed_box(clearance)
    up, low = split_w(upper, ipopt.n)[1], split_w(lower, ipopt.n)[1]
    np.testing.assert_allclose(up[[2, 3]], [[prm.v_tight, prm.vy_tight, LIMITS.omega_max]] * 2)
    np.testing.assert_allclose(low[[2, 3], :2], [[-prm.v_tight, -prm.vy_tight]] * 2)
    half = [0.5 * (prm.v_tight + LIMITS.vx_max), 0.5 * (prm.vy_tight + LIMITS.vy_max), LIMITS.omega_max]
    np.testing.assert_allclose(up[[5, 6]], [half] * 2)
    np.testing.assert_allclose(up[0], [LIMITS.vx_max, LIMITS.vy_max, LIMITS.omega_max])
    np.testing.assert_allclose(low[0], [LIMITS.vx_min, -LIMITS.vy_max, -LIMITS.omega_max])
    assert np.all(split_w(lower, ipopt.n)[2] == 0.0) and np.all(np.isinf(split_w(upper, ipopt.n)[2]))


@pytest.mark.parametrize("solver", ["ipopt", "rti"])
def test_a_post_dead_ahead_is_passed_with_the_margin(solver: str) -> None:
    """A 5 cm post 1 m ahead, on the straight path itself (no planner to route round it): the MPC
    alone drives past it, and the footprint never comes closer than the margin."""
    controller = MpcController(MpcParams(solver=solver), LIMITS)
    footprint = Footprint()
    post = disc(1.0, 0.0, radius=0.05, n=16)
    pose, u = np.zeros(3), np.zeros(3)
    least = math.inf
    for _ in range(80):
        sol = controller.solve(pose, STRAIGHT, post, u)
        u = sol.controls[0] if sol.success else np.zeros(3)
        pose = integrate(pose, u, 0.1)
        least = min(least, footprint.clearance(pose, post))
    assert pose[0] > 2.0  # past the post, not stopped in front of it
    assert least >= footprint.margin_m


@pytest.mark.parametrize(("solver", "retired"), [("ipopt", 32), ("rti", 32), ("rti", 1)])
def test_an_episode_solves_alike_whatever_ran_before_it(
    solver: str, retired: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """start_episode gives the solvers fresh memory: a closed loop after three others solves bit
    for bit as on a new controller. osqp keeps its workspace between calls, so reset alone let the
    last bits of an RTI step depend on the previous episodes; and a new buffer of the same function
    got the memory that an earlier one released, so the third episode ran on the first one's
    workspace (1e-14 apart after 30 ticks, where one episode before it showed nothing). With one
    retired buffer, the function is copied anew from its serialization too."""
    monkeypatch.setattr(nlp, "RETIRED_BUFFERS", retired)
    params = MpcParams(horizon=N, solver=solver)
    fresh = MpcController(params, LIMITS)
    fresh.start_episode()
    expected, _ = closed_loop(fresh, disc(2.5, 0.3), ticks=30)
    used = MpcController(params, LIMITS)
    earlier = (disc(1.5, -0.3), disc(3.0, 0.4)), (disc(1.2, -0.2), disc(2.0, 0.5)), (disc(1.8, 0.2), disc(2.6, -0.4))
    for before in earlier:
        closed_loop(used, np.vstack(before), ticks=30)
        used.start_episode()
    again, _ = closed_loop(used, disc(2.5, 0.3), ticks=30)
    assert np.array_equal(again, expected)


@pytest.mark.parametrize(("start", "speed"), [((1.5, -3.0), 1.0), ((1.2, -1.5), 0.5)])
def test_closed_loop_gives_way_to_a_crossing_pedestrian(start: tuple[float, float], speed: float) -> None:
    # A pedestrian walks across the straight path, seen by the full horizon (N = 50). Where it
    # will be only at each predicted state's time, the robot cuts in front of it (mover_yield_s =
    # 0); holding also the stretch it walks in the next second, the robot passes behind it.
    footprint = Footprint()

    def robot_ahead_at_crossing(controller: MpcController) -> float:
        controller.reset()
        pose, u, centre, least, ahead = np.zeros(3), np.zeros(3), np.array(start), math.inf, math.nan
        for _ in range(80):
            walker = disc(*centre, radius=0.25, n=16)
            movers = Movers(walker, np.repeat([[0.0, speed]], len(walker), axis=0))
            sol = controller.solve(pose, STRAIGHT, np.empty((0, 2)), u, movers=movers)
            assert sol.success
            u = sol.controls[0]
            pose = integrate(pose, u, 0.1)
            centre = centre + np.array([0.0, speed * 0.1])
            if math.isnan(ahead) and centre[1] >= 0.0:
                ahead = pose[0] - centre[0]  # [m] > 0: the robot is past the walk when the pedestrian crosses
            least = min(least, footprint.clearance(pose, disc(*centre, radius=0.25, n=16)))
        assert pose[0] > 3.5, "it got past"
        assert least >= footprint.margin_m
        return ahead

    assert MpcParams().mover_yield_s == 1.0
    assert robot_ahead_at_crossing(MpcController(MpcParams(), LIMITS)) < 0.0
    assert robot_ahead_at_crossing(MpcController(MpcParams(mover_yield_s=0.0), LIMITS)) > 0.0


@pytest.mark.parametrize("start", [(1.5, -3.0), (2.0, -3.0)])
def test_closed_loop_keeps_clear_of_a_crossing_pedestrian_only_with_its_velocity(start: tuple[float, float]) -> None:
    # A pedestrian walks across the straight path at 1 m/s, timed to meet the robot. Seen as
    # static (its returns where it is now), the robot drives into its walk; with its velocity
    # (shared.moving: the NLP sees it where it will be, and nothing of its walk ahead), it keeps
    # clear by the margin.
    footprint = Footprint()
    ipopt = MpcController(MpcParams(horizon=N, mover_yield_s=0.0), LIMITS)

    def least_clearance(predict: bool) -> float:
        ipopt.reset()
        pose, u, centre, least = np.zeros(3), np.zeros(3), np.array(start), math.inf
        for _ in range(80):
            walker = disc(*centre, radius=0.25, n=16)
            movers = Movers(walker, np.repeat([[0.0, 1.0]], len(walker), axis=0))
            if predict:
                sol = ipopt.solve(pose, STRAIGHT, np.empty((0, 2)), u, movers=movers)
            else:
                sol = ipopt.solve(pose, STRAIGHT, walker, u)
            assert sol.success
            u = sol.controls[0]
            pose = integrate(pose, u, 0.1)
            centre = centre + np.array([0.0, 0.1])
            least = min(least, footprint.clearance(pose, disc(*centre, radius=0.25, n=16)))
        assert pose[0] > 4.0, "it got past"
        return least

    assert least_clearance(predict=False) < 0.0
    assert least_clearance(predict=True) >= footprint.margin_m
    ipopt.reset()
    plain = ipopt.solve(np.zeros(3), STRAIGHT, disc(*start)).states
    ipopt.reset()
    assert np.array_equal(ipopt.solve(np.zeros(3), STRAIGHT, disc(*start), movers=Movers.none()).states, plain)


def same_solution(a: MpcSolution, b: MpcSolution) -> bool:
    """Equal to the bit, but for the solve time."""
    return (
        np.array_equal(a.states, b.states)
        and np.array_equal(a.controls, b.controls)
        and np.array_equal(a.reference, b.reference)
        and (a.status, a.iterations, a.cost, a.success) == (b.status, b.iterations, b.cost, b.success)
    )


@pytest.mark.parametrize("solver", ["ipopt", "rti"])
def test_a_prepared_tick_solves_as_solve_does_and_an_overtaken_preparation_is_made_again(solver: str) -> None:
    """The MPC service prepares each lock-step tick before its path is in (``prepare``): a closed
    loop past a post and a crossing pedestrian, solved that way, is ``solve``'s bit for bit. A
    preparation that a solve overtook (made from the warm start before it) is not used as it is."""
    params = MpcParams(horizon=N, solver=solver)
    whole, split = MpcController(params, LIMITS), MpcController(params, LIMITS)
    pose, u, centre, post = np.zeros(3), np.zeros(3), np.array([2.0, -2.0]), disc(2.5, 0.6)
    for _ in range(25):
        walker = disc(*centre, radius=0.25, n=16)
        movers = Movers(walker, np.repeat([[0.0, 1.0]], len(walker), axis=0))
        expected = whole.solve(pose, STRAIGHT, post, u, movers=movers)
        assert same_solution(split.solve_prepared(split.prepare(pose, post, movers), STRAIGHT, u), expected)
        u = expected.controls[0]
        pose = integrate(pose, u, 0.1)
        centre = centre + np.array([0.0, 0.1])
    overtaken = split.prepare(pose, post)
    assert same_solution(split.solve(pose, STRAIGHT, post, u), whole.solve(pose, STRAIGHT, post, u))
    assert not np.array_equal(overtaken.guess[0], split.prepare(pose, post).guess[0])  # it is stale
    assert same_solution(split.solve_prepared(overtaken, STRAIGHT, u), whole.solve(pose, STRAIGHT, post, u))
