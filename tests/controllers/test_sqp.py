"""The box SQP: exact QP subproblem, convergence against SciPy, line search, backends."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import Bounds, lsq_linear, minimize

from controllers import DMPCConfig
from controllers.boxqp import box_qp, damped_bfgs_update
from controllers.cost import TERM_NAMES, cost_and_grad, rollout
from controllers.dmpc import shift_horizon
from controllers.local import solve_local
from controllers.problem import LocalProblem, select_obstacles
from controllers.sqp import (
    HESSIAN_MODEL,
    REQUEST_DONE,
    REQUEST_VALUE_GRADIENT,
    STATUS_NAMES,
    SolveResult,
    minimize_box,
    sqp_continue,
    sqp_start,
    sqp_summary,
    sqp_views,
    sqp_workspace,
)

CFG = DMPCConfig()
H = CFG.horizon
LOWER, UPPER = CFG.bounds()
EPS = np.finfo(float).eps

# What these tests check of a minimiser: its cost is no worse than a reference solver's and
# its projected gradient (the KKT residual of a box problem) is small. Never the digits of
# another solver's x: on a problem with condition number 100, two minimisers with equal cost
# to 1e-9 may differ by 1e-5 in x, and which one a solver stops at depends on the CPU's
# floating-point path.


def projected_gradient(x, g, lower, upper):
    """``||x - clip(x - g, lower, upper)||_inf``: zero exactly at a KKT point of the box
    problem (free coordinates have ``g = 0``, ones on a bound a gradient pushing outward)."""
    x = np.ravel(x)
    return float(np.max(np.abs(x - np.clip(x - np.ravel(g), lower, upper))))


def rounding_floor(f, curvature):
    """The smallest projected gradient a line search on ``f`` can resolve.

    A step along a gradient of size ``r`` lowers ``f`` by about ``r**2 / (2 L)`` (``L``: the
    largest curvature); once that is below ``f``'s rounding, ``eps |f|``, no Armijo test can
    see it (that is when the SQP reports ``line_search_failed``). So ``r`` can only be driven
    to ``sqrt(2 L eps |f|)``; the tests allow 10 times that, for the rounding of ``f``'s sums.
    """
    return math.sqrt(2.0 * curvature * EPS * max(abs(f), 1.0))


def random_spd(rng, n, cond=1e3):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return q @ np.diag(np.geomspace(1.0, cond, n)) @ q.T


def run_box_qp(B, g, lo, hi):
    n = g.size
    d = np.empty(n)
    passes = box_qp(
        B, g, lo, hi, d, np.empty(n, np.int64), np.empty(n, np.int64), np.empty((n, n)), np.empty(n)
    )
    return d, passes


@pytest.mark.parametrize("seed", range(20))
def test_box_qp_is_exact(seed):
    # min g'd + d'Bd/2 = ||L'd + L^-1 g||^2 / 2 + const: bounded least squares solves it too.
    rng = np.random.default_rng(seed)
    n = 15
    B = random_spd(rng, n)
    g = rng.normal(0, 50, n)
    lo, hi = -rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    lo[:3] = 0.0  # iterate on a bound
    d, passes = run_box_qp(B, g, lo, hi)
    assert passes > 0
    L = np.linalg.cholesky(B)
    exact = lsq_linear(L.T, -np.linalg.solve(L, g), bounds=(lo, hi), method="bvls", tol=1e-14).x
    assert np.all(d >= lo) and np.all(d <= hi)
    q = lambda v: g @ v + 0.5 * v @ B @ v  # noqa: E731
    # Both are exact solutions: their costs differ by q's rounding, n eps (|g||d| + |d||B||d|),
    # about 1e-13 of |q| here; 1e-9 leaves room and still catches a wrong active set.
    assert q(d) <= q(exact) + 1e-9 * abs(q(exact))
    # "Exact" means KKT to rounding: the free block is solved by Cholesky, whose error in the
    # gradient B d + g is at most ~ n cond(B) eps times its terms' size; allow 10x that.
    scale = np.abs(g).max() + np.abs(B).sum(axis=1).max() * np.abs(d).max()
    assert projected_gradient(d, g + B @ d, lo, hi) <= 10 * n * 1e3 * EPS * scale


def test_damped_bfgs_keeps_the_model_positive_definite():
    rng = np.random.default_rng(0)
    B = random_spd(rng, 6, cond=10.0)
    for _ in range(50):
        s, y = rng.normal(size=6), rng.normal(size=6)
        damped_bfgs_update(B, s, y, False)  # s'y is often negative here
        assert np.linalg.eigvalsh(B).min() > 0
    # an ordinary pair (s'y > 0.2 s'Bs) gets the exact BFGS secant condition B s = y
    s = rng.normal(size=6)
    y = B @ s * 2.0
    damped_bfgs_update(B, s, y, False)
    np.testing.assert_allclose(B @ s, y, rtol=1e-10)


def quadratic(B, c):
    return lambda x: (0.5 * (x - c) @ B @ (x - c), B @ (x - c))


def box_quadratic(seed, n=15, cond=100.0):
    rng = np.random.default_rng(seed)
    B = random_spd(rng, n, cond=cond)
    centre = rng.normal(0, 2, n)  # optimum outside the box in some coordinates
    return B, centre, -np.ones(n), np.ones(n)


def solve_box_quadratic(B, centre, lower, upper):
    return minimize_box(
        quadratic(B, centre),
        np.zeros(centre.size),
        lower,
        upper,
        max_iterations=200,
        optimality_tolerance=1e-9,
        step_tolerance=1e-14,
    )


def is_box_quadratic_optimum(x, B, centre, lower, upper, reference_cost):
    """Cost no worse than the reference and KKT residual at the rounding floor."""
    f, g = quadratic(B, centre)(np.ravel(x))
    # A point with projected gradient r costs at most r^2 / (2 lambda_min) above the optimum
    # (strong convexity, lambda_min = 1): with r at 10x the floor below that is ~1e-9, under
    # the 1e-9 |f| allowed here (f ~ 1e2 on these problems).
    no_worse = f <= reference_cost + 1e-9 * max(1.0, abs(reference_cost))
    curvature = np.linalg.eigvalsh(B).max()
    stationary = projected_gradient(x, g, lower, upper) <= 10 * rounding_floor(f, curvature)
    return no_worse and stationary


@pytest.mark.parametrize("seed", range(8))
def test_sqp_matches_scipy_on_random_box_quadratics(seed):
    B, centre, lower, upper = box_quadratic(seed)
    ours = solve_box_quadratic(B, centre, lower, upper)
    ref = minimize(
        quadratic(B, centre),
        np.zeros(centre.size),
        jac=True,
        method="SLSQP",
        bounds=Bounds(lower, upper),
        options={"maxiter": 500, "ftol": 1e-15},
    )
    assert ours.success and ref.success
    assert np.all(ours.x >= lower) and np.all(ours.x <= upper)
    assert is_box_quadratic_optimum(ours.x, B, centre, lower, upper, ref.fun)


@pytest.mark.parametrize("seed", range(8))
def test_the_optimality_check_rejects_a_wrong_minimiser(seed):
    # The check above can fail: one free coordinate moved by 1e-3 (a gradient of at least
    # lambda_min * 1e-3 there, 16x the largest tolerance), or one binding bound left by 1e-3,
    # is refused.
    B, centre, lower, upper = box_quadratic(seed)
    x = solve_box_quadratic(B, centre, lower, upper).x
    free = np.flatnonzero((x > lower) & (x < upper))
    bound = np.flatnonzero((x == lower) | (x == upper))
    assert free.size and bound.size
    moved = x.copy()
    moved[free[0]] += 1e-3 if x[free[0]] < 0 else -1e-3  # towards the middle: still feasible
    assert not is_box_quadratic_optimum(moved, B, centre, lower, upper, np.inf)
    inside = x.copy()
    inside[bound[0]] -= 1e-3 * np.sign(x[bound[0]])
    assert not is_box_quadratic_optimum(inside, B, centre, lower, upper, np.inf)


def test_exact_hessian_solves_a_box_quadratic_in_one_iteration():
    rng = np.random.default_rng(1)
    B = random_spd(rng, 10, cond=50.0)
    centre = rng.normal(0, 2, 10)
    result = minimize_box(
        quadratic(B, centre),
        np.zeros(10),
        -1.0,
        1.0,
        hessian=lambda x: B,
        max_iterations=5,
        optimality_tolerance=1e-8,
    )
    assert result.status == "converged" and result.iterations == 1


def test_nonconvex_rosenbrock_in_a_box():
    def rosen(x):
        f = np.sum(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)
        g = np.zeros_like(x)
        g[:-1] = -400 * x[:-1] * (x[1:] - x[:-1] ** 2) - 2 * (1 - x[:-1])
        g[1:] += 200 * (x[1:] - x[:-1] ** 2)
        return f, g

    lower, upper = np.full(4, -2.0), np.array([2.0, 2.0, 0.5, 2.0])
    ours = minimize_box(
        rosen,
        np.zeros(4),
        lower,
        upper,
        max_iterations=300,
        optimality_tolerance=1e-8,
        step_tolerance=1e-14,
    )
    ref = minimize(
        rosen,
        np.zeros(4),
        jac=True,
        method="L-BFGS-B",
        bounds=Bounds(lower, upper),
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000},
    )
    assert ours.status == "converged"
    # No worse than L-BFGS-B (nonconvex: a different local minimum would cost more); 1e-9
    # relative is f's rounding with room, far below the gap between local minima.
    assert ours.cost <= ref.fun + 1e-9 * max(1.0, abs(ref.fun))
    gradient = rosen(ours.x)[1]
    assert projected_gradient(ours.x, gradient, lower, upper) <= 1e-8  # what we asked for
    assert ours.x[2] == upper[2] and gradient[2] < 0  # the bound is active, and binding


# ----------------------------------------------------------------------------- robot problems


def tracking_problems(seed, steps=12):
    """Leader and follower problems from a short closed loop on a curve past obstacles,
    each with the shifted previous solution as warm start (what the controller sees)."""
    rng = np.random.default_rng(seed)
    dt, radius, speed = CFG.dt, rng.uniform(6, 12), rng.uniform(0.5, 0.9)

    def ref(t):
        phi = speed * t / radius
        return np.stack((radius * np.sin(phi), radius * (1 - np.cos(phi)), phi), -1)

    cells = ref(np.array(1.5))[:2] + np.array([[0.0, -3.2 - i] for i in range(3)])
    offset = np.array([-1.4, 1.4])
    exact = CFG.replace(hessian="gauss-newton", max_iterations=30)
    lead = ref(np.array(0.0)) + np.array([0.3, -0.2, 0.1])
    foll = np.array([-1.8, 1.0, -0.1])
    V_lead, V_foll, out = np.zeros((H, 3)), np.zeros((H, 3)), []
    for step in range(steps):
        anchor = ref(dt * (step + np.arange(H + 1)))
        p_lead = LocalProblem(CFG, lead, anchor, obstacles=select_obstacles(cells, lead, CFG))
        w_lead = shift_horizon(V_lead)
        V_lead = solve_local(p_lead, exact, w_lead).x
        pred = rollout(lead, V_lead, dt)
        p_foll = LocalProblem(
            CFG,
            foll,
            pred,
            offset,
            True,
            pred[None],
            np.array([2.0]),
            select_obstacles(cells, foll, CFG),
        )
        w_foll = shift_horizon(V_foll)
        V_foll = solve_local(p_foll, exact, w_foll).x
        out += [(p_lead, w_lead), (p_foll, w_foll)]
        lead, foll = rollout(lead, V_lead[:1], dt)[1], rollout(foll, V_foll[:1], dt)[1]
    return out


def scipy_optimum(problem, warm):
    grad, terms, none = np.empty(3 * H), np.empty(len(TERM_NAMES)), np.empty((0, 0))
    args = problem.arrays()

    def fun(v):
        f = cost_and_grad(np.ascontiguousarray(v), *args, True, grad, terms, none)
        return f, grad.copy()

    res = minimize(
        fun,
        warm.ravel(),
        jac=True,
        method="SLSQP",
        bounds=Bounds(LOWER, UPPER),
        options={"maxiter": 500, "ftol": 1e-14},
    )
    return cost_and_grad(np.ascontiguousarray(res.x), *args, False, grad, terms, none)


@pytest.fixture(scope="module")
def problems():
    return tracking_problems(0) + tracking_problems(1)


@pytest.fixture(scope="module")
def optima(problems):
    return [scipy_optimum(p, w) for p, w in problems]


def test_converged_sqp_matches_converged_scipy(problems, optima):
    cfg = CFG.replace(max_iterations=200, optimality_tolerance=1e-8, step_tolerance=1e-13)
    grad, terms = np.empty(3 * H), np.empty(len(TERM_NAMES))
    hess = np.empty((3 * H, 3 * H))
    for (problem, warm), best in zip(problems, optima, strict=True):
        result = solve_local(problem, cfg, warm)
        # The smallest curvature is at least the effort weight's 2 * 0.1, so a point with a
        # projected gradient at the 10x floor below (<= 6e-6) costs at most ~1e-10 above the
        # optimum: 1e-9 relative (or absolute, for costs below 1) is rounding with room.
        assert result.cost <= best + 1e-9 * max(1.0, abs(best))
        x = np.ascontiguousarray(result.x.ravel())
        # The SQP minimises the smooth merit (equal to the paper cost away from r_obs): its
        # gradient, and the Gauss-Newton model's largest curvature for the floor.
        f = cost_and_grad(x, *problem.arrays(), True, grad, terms, hess)
        floor = rounding_floor(f, np.linalg.eigvalsh(hess).max())
        assert projected_gradient(x, grad, LOWER, UPPER) <= 10 * floor


@pytest.mark.parametrize("hessian", ["bfgs", "gauss-newton"])
def test_five_iterations_reach_half_a_percent_of_the_optimum(problems, optima, hessian):
    cfg = CFG.replace(hessian=hessian)
    for (problem, warm), best in zip(problems, optima, strict=True):
        result = solve_local(problem, cfg, warm)
        assert result.iterations <= 5
        assert result.cost <= best * 1.005


@pytest.mark.parametrize("solver", ["sqp", "slsqp", "slsqp-fd"])
def test_every_backend_returns_a_feasible_solve_result(problems, solver):
    cfg = CFG.replace(solver=solver, max_iterations=3)
    far = LocalProblem(CFG, np.zeros(3), np.tile([30.0, -30.0, 3.0], (H + 1, 1)))
    for problem, warm in [*problems[:4], (far, np.zeros((H, 3)))]:
        result = solve_local(problem, cfg, warm)
        assert isinstance(result, SolveResult)
        assert result.x.shape == (H, 3) and result.success
        assert result.status in STATUS_NAMES and result.iterations <= 3
        assert np.all(result.x.ravel() >= LOWER) and np.all(result.x.ravel() <= UPPER)
        assert result.time_s >= 0.0 and math.isfinite(result.cost)
    assert np.allclose(np.abs(solve_local(far, cfg).x[:, :2]), 1.0, atol=0.05)  # saturated


def test_line_search_rejects_a_step_onto_the_collision_plateau():
    # The target lies behind an obstacle 0.25 beyond r_obs: the full QP step drives straight
    # at it and would end inside r_obs; the line search must refuse it.
    obstacle = np.array([[CFG.obstacle_radius + 0.25, 0.0]])
    problem = LocalProblem(
        CFG, np.zeros(3), np.tile([6.0, 0.0, 0.0], (H + 1, 1)), obstacles=obstacle
    )
    grad, terms, none = np.empty(3 * H), np.empty(len(TERM_NAMES)), np.empty((0, 0))
    args = problem.arrays()
    hess = np.empty((3 * H, 3 * H))
    w, iw = sqp_workspace(3 * H)
    x, _, xt, gt, B = sqp_views(w, 3 * H)
    request = sqp_start(w, iw, np.zeros(3 * H), LOWER, UPPER, 5, 5e-3, 1e-4, HESSIAN_MODEL)
    trials = []
    while request != REQUEST_DONE:
        if request == REQUEST_VALUE_GRADIENT:
            f = cost_and_grad(xt, *args, True, gt, terms, none)
            trials.append((xt.copy(), f))
            request = sqp_continue(w, iw, f)
        else:
            cost_and_grad(x, *args, True, grad, terms, hess)
            B[:, :] = hess
            request = sqp_continue(w, iw, 0.0)
    entered = [v for v, f in trials if f >= CFG.collision_cost]
    assert entered, "the construction should make the full step enter r_obs"
    assert (
        np.min(np.linalg.norm(rollout(np.zeros(3), entered[0], CFG.dt)[1:, :2] - obstacle, axis=1))
        <= CFG.obstacle_radius
    )
    f, iterations, _, _ = sqp_summary(w, iw)
    assert iterations >= 1 and f < CFG.collision_cost
    path = rollout(np.zeros(3), x, CFG.dt)
    assert np.min(np.linalg.norm(path[1:, :2] - obstacle, axis=1)) > CFG.obstacle_radius
    assert path[-1, 0] > 0.1  # it still moved towards the target
    # and the packaged solver agrees
    result = solve_local(problem, CFG)
    assert result.cost < CFG.collision_cost and result.x[0, 0] > 0


def test_errors_are_reported_not_raised():
    def broken(x):
        raise ValueError("boom")

    result = minimize_box(broken, np.zeros(3), -1.0, 1.0)
    assert result.status == "error" and not result.success
    nan = minimize_box(lambda x: (math.nan, np.zeros(3)), np.zeros(3), -1.0, 1.0)
    assert nan.status == "error" and not nan.success
    with pytest.raises(ValueError, match="method"):
        minimize_box(broken, np.zeros(3), -1.0, 1.0, method="ipopt")
    calls = []
    bad_start = minimize_box(
        lambda x: calls.append(x) or (0.0, np.zeros(3)), np.array([0.0, np.nan, 0.0]), -1.0, 1.0
    )
    assert bad_start.status == "error" and not calls


@pytest.mark.parametrize("solver", ["sqp", "slsqp", "slsqp-fd"])
def test_non_finite_warm_start_gives_an_error_result(solver):
    problem = LocalProblem(CFG, np.zeros(3), np.tile([1.0, 0.0, 0.0], (H + 1, 1)))
    warm = np.zeros((H, 3))
    warm[2, 1] = np.inf
    result = solve_local(problem, CFG.replace(solver=solver), warm)
    assert result.status == "error" and not result.success
    assert np.all(np.isfinite(result.x)) and result.x.shape == (H, 3)
    with pytest.raises(ValueError, match="warm_start"):
        solve_local(problem, CFG, np.zeros(3 * H + 1))


@pytest.mark.parametrize("method", ["sqp", "slsqp", "slsqp-fd"])
def test_max_iterations_is_honoured(method):
    rosen = lambda x: (  # noqa: E731
        (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2,
        np.array([-2 * (1 - x[0]) - 400 * x[0] * (x[1] - x[0] ** 2), 200 * (x[1] - x[0] ** 2)]),
    )
    result = minimize_box(rosen, np.array([-1.2, 1.0]), -2.0, 2.0, method=method, max_iterations=2)
    assert result.iterations <= 2 and result.status in ("max_iterations", "line_search_failed")
