"""Box-constrained SQP and SciPy reference backends. Knows nothing of robots.

Problem: ``min f(x)`` subject to ``lower <= x <= upper``. With only bounds, the SQP
subproblem (paper eq. 16-17) is a bound-constrained QP that we solve *exactly* with a primal
active-set method, and the merit function of the line search is ``f`` itself because every
iterate is kept feasible.

Compiled solver, reverse-communication style
--------------------------------------------
The solver is a numba state machine (:func:`sqp_start`, :func:`sqp_continue`) that never
calls the objective itself; it *asks* for evaluations::

    w, iw = sqp_workspace(n)
    request = sqp_start(w, iw, x0, lower, upper, max_iter, opt_tol, step_tol, hessian_mode)
    x, g, xt, gt, B = sqp_views(w, n)
    while request != REQUEST_DONE:
        if request == REQUEST_VALUE_GRADIENT:  # f and its gradient at xt, gradient into gt
            request = sqp_continue(w, iw, fun(xt, gt))
        else:                                  # REQUEST_HESSIAN: Hessian model at x into B
            hessian(x, B)
            request = sqp_continue(w, iw, 0.0)

Why not pass a jitted objective as an argument? That works and is fast inside jitted code,
but numba cannot cache a function that receives a dispatcher, so every process would pay
the compile again; calling it from Python also costs ~14 us of argument boxing per solve.
With reverse communication every piece is ``cache=True`` and a caller writes the loop above
in its own jitted function (``controllers.local._solve_sqp`` does, with the cost kernel).
:func:`minimize_box` runs the same loop in Python for arbitrary callables.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from controllers.boxqp import box_qp, damped_bfgs_update

__all__ = [
    "HESSIAN_BFGS",
    "HESSIAN_BFGS_FROM_MODEL",
    "HESSIAN_MODEL",
    "METHODS",
    "REQUEST_DONE",
    "REQUEST_HESSIAN",
    "REQUEST_VALUE_GRADIENT",
    "STATUS_NAMES",
    "SolveResult",
    "minimize_box",
    "sqp_continue",
    "sqp_start",
    "sqp_summary",
    "sqp_views",
    "sqp_workspace",
]

METHODS = ("sqp", "slsqp", "slsqp-fd")

REQUEST_DONE = 0
REQUEST_VALUE_GRADIENT = 1
REQUEST_HESSIAN = 2

# Hessian models: damped BFGS from the identity (fmincon's default), the caller's model at
# every iterate (e.g. Gauss-Newton), or damped BFGS started from the caller's model at x0.
HESSIAN_BFGS = 0
HESSIAN_MODEL = 1
HESSIAN_BFGS_FROM_MODEL = 2

STATUS_NAMES = ("max_iterations", "converged", "step_tolerance", "line_search_failed", "error")
_MAX_ITER, _CONVERGED, _SMALL_STEP, _LS_FAILED, _ERROR = range(5)

# Armijo constant and backtracking limits. Twelve halvings (alpha >= 2.4e-4) are plenty for
# a warm-started 15-variable problem; a step onto the collision plateau raises f by 1e6 and
# is rejected by the Armijo test like any other non-decreasing step.
_ARMIJO_C1 = 1e-4
_MAX_BACKTRACKS = 12
_BACKTRACK = 0.5

# Layout of the integer state ``iw`` and the float workspace ``w``.
_PHASE, _ITER, _NBACK, _STATUS, _NFEV, _MAXIT, _HMODE, _N = range(8)
_IHDR = 8
_INIT, _WAIT_HESS, _WAIT_TRIAL, _FINISHED = range(4)
_NEW_ITERATION = -1
_F, _ALPHA, _GD, _OPTTOL, _STEPTOL = range(5)
_FHDR = 8
_X, _G, _XT, _GT, _D, _S, _Y, _LO, _HI, _QLO, _QHI, _QR = range(12)
_NVEC = 12


@dataclass(frozen=True, eq=False)
class SolveResult:
    """Outcome of one solve, whatever the backend.

    Attributes:
        x: The solution, in the shape of the initial guess; always within the bounds.
        cost: Objective value at ``x`` (``controllers.local.solve_local`` reports the paper's
            cost there, not the solver's smoothed merit).
        iterations: SQP iterations taken (accepted steps for ``"sqp"``; SciPy's ``nit``).
        status: ``"converged"`` (projected gradient within tolerance), ``"step_tolerance"``,
            ``"max_iterations"``, ``"line_search_failed"`` or ``"error"``.
        time_s: Wall-clock time of the solve [s].
        success: ``x`` is usable: finite, within bounds, and the solver did not error.
            Stopping at ``max_iterations`` is the normal MPC case and counts as success.
    """

    x: np.ndarray
    cost: float
    iterations: int
    status: str
    time_s: float
    success: bool


# --------------------------------------------------------------------------- compiled core


@njit(cache=True, error_model="numpy")
def sqp_workspace(n):
    """Allocates the float workspace and integer state for an ``n``-variable solve."""
    w = np.zeros(_FHDR + _NVEC * n + 2 * n * n)
    iw = np.zeros(_IHDR + 2 * n, dtype=np.int64)
    iw[_N] = n
    return w, iw


@njit(cache=True, error_model="numpy")
def sqp_views(w, n):
    """Views ``(x, g, xt, gt, B)`` into the workspace: iterate, its gradient, trial point,
    trial gradient (written by the caller) and Hessian model (written on REQUEST_HESSIAN)."""
    o = _FHDR
    return (
        w[o + _X * n : o + (_X + 1) * n],
        w[o + _G * n : o + (_G + 1) * n],
        w[o + _XT * n : o + (_XT + 1) * n],
        w[o + _GT * n : o + (_GT + 1) * n],
        w[o + _NVEC * n : o + _NVEC * n + n * n].reshape((n, n)),
    )


@njit(cache=True, error_model="numpy")
def _vec(w, k, n):
    return w[_FHDR + k * n : _FHDR + (k + 1) * n]


@njit(cache=True, error_model="numpy")
def sqp_summary(w, iw):
    """``(f, iterations, status_code, function_evaluations)`` of the current state."""
    return w[_F], iw[_ITER], iw[_STATUS], iw[_NFEV]


@njit(cache=True, error_model="numpy")
def sqp_start(w, iw, x0, lower, upper, max_iterations, opt_tol, step_tol, hessian_mode):
    """Starts a solve at ``x0`` (clipped into the box); returns the first request.

    ``hessian_mode`` is one of ``HESSIAN_BFGS``, ``HESSIAN_MODEL``,
    ``HESSIAN_BFGS_FROM_MODEL``; the last two issue ``REQUEST_HESSIAN``. A non-finite
    ``x0`` or an empty box finishes at once with status ``"error"`` (``x`` is then the
    projection of zero, still within the box when the box is valid).
    """
    n = iw[_N]
    x = _vec(w, _X, n)
    xt = _vec(w, _XT, n)
    lo = _vec(w, _LO, n)
    hi = _vec(w, _HI, n)
    iw[_PHASE] = _INIT
    iw[_ITER] = 0
    iw[_NFEV] = 0
    iw[_STATUS] = _MAX_ITER
    iw[_MAXIT] = max_iterations
    iw[_HMODE] = hessian_mode
    w[_OPTTOL] = opt_tol
    w[_STEPTOL] = step_tol
    w[_F] = math.nan
    bad = False
    for i in range(n):
        lo[i] = lower[i]
        hi[i] = upper[i]
        bad = bad or not (math.isfinite(x0[i]) and lo[i] <= hi[i])
        x[i] = min(max(x0[i] if math.isfinite(x0[i]) else 0.0, lo[i]), hi[i])
        xt[i] = x[i]
    if bad:
        return _finish(iw, _ERROR)
    return REQUEST_VALUE_GRADIENT


@njit(cache=True, error_model="numpy")
def _finish(iw, status):
    iw[_STATUS] = status
    iw[_PHASE] = _FINISHED
    return REQUEST_DONE


@njit(cache=True, error_model="numpy")
def _projected_gradient_inf(x, g, lo, hi):
    worst = 0.0
    for i in range(x.size):
        step = x[i] - min(max(x[i] - g[i], lo[i]), hi[i])
        worst = max(worst, abs(step))
    return worst


@njit(cache=True, error_model="numpy")
def sqp_continue(w, iw, f):
    """Feeds the requested evaluation back (``f`` at the trial point, or ``0.0`` after a
    Hessian request) and returns the next request."""
    request = _absorb(w, iw, f)
    if request != _NEW_ITERATION:
        return request
    # A single call site on purpose: LLVM inlines the whole box QP at each one, and numba's
    # compile time grows with every copy.
    return _begin_iteration(w, iw)


@njit(cache=True, error_model="numpy")
def _absorb(w, iw, f):
    """Takes in one evaluation; returns the next request or _NEW_ITERATION."""
    n = iw[_N]
    x, g, xt, gt, B = sqp_views(w, n)
    lo = _vec(w, _LO, n)
    hi = _vec(w, _HI, n)
    phase = iw[_PHASE]
    if phase == _FINISHED:
        return REQUEST_DONE
    if phase == _WAIT_HESS:
        for i in range(n):
            for j in range(n):
                if not math.isfinite(B[i, j]):
                    return _finish(iw, _ERROR)
        return _NEW_ITERATION
    iw[_NFEV] += 1
    if phase == _INIT:
        w[_F] = f
        if not math.isfinite(f):
            return _finish(iw, _ERROR)
        for i in range(n):
            g[i] = gt[i]
            if not math.isfinite(g[i]):
                return _finish(iw, _ERROR)
        if _projected_gradient_inf(x, g, lo, hi) <= w[_OPTTOL]:
            return _finish(iw, _CONVERGED)
        if iw[_MAXIT] <= 0:
            return _finish(iw, _MAX_ITER)
        if iw[_HMODE] != HESSIAN_BFGS:
            iw[_PHASE] = _WAIT_HESS
            return REQUEST_HESSIAN
        B[:, :] = 0.0
        for i in range(n):
            B[i, i] = 1.0
        return _NEW_ITERATION
    # phase == _WAIT_TRIAL: Armijo test on the trial point xt.
    alpha = w[_ALPHA]
    if not (math.isfinite(f) and f <= w[_F] + _ARMIJO_C1 * alpha * w[_GD]):
        iw[_NBACK] += 1
        if iw[_NBACK] > _MAX_BACKTRACKS:
            return _finish(iw, _LS_FAILED)
        alpha *= _BACKTRACK
        w[_ALPHA] = alpha
        d = _vec(w, _D, n)
        for i in range(n):
            xt[i] = min(max(x[i] + alpha * d[i], lo[i]), hi[i])
        return REQUEST_VALUE_GRADIENT
    s = _vec(w, _S, n)
    y = _vec(w, _Y, n)
    step = 0.0
    for i in range(n):
        s[i] = xt[i] - x[i]
        y[i] = gt[i] - g[i]
        step = max(step, abs(s[i]))
        x[i] = xt[i]
        g[i] = gt[i]
    w[_F] = f
    iw[_ITER] += 1
    if _projected_gradient_inf(x, g, lo, hi) <= w[_OPTTOL]:
        return _finish(iw, _CONVERGED)
    if step <= w[_STEPTOL]:
        return _finish(iw, _SMALL_STEP)
    if iw[_ITER] >= iw[_MAXIT]:
        return _finish(iw, _MAX_ITER)
    if iw[_HMODE] == HESSIAN_MODEL:
        iw[_PHASE] = _WAIT_HESS
        return REQUEST_HESSIAN
    damped_bfgs_update(B, s, y, iw[_ITER] == 1 and iw[_HMODE] == HESSIAN_BFGS)
    return _NEW_ITERATION


@njit(cache=True, error_model="numpy")
def _begin_iteration(w, iw):
    """Solves the box-QP subproblem at x and proposes the full step as the trial point."""
    n = iw[_N]
    x, g, xt, _, B = sqp_views(w, n)
    lo = _vec(w, _LO, n)
    hi = _vec(w, _HI, n)
    d = _vec(w, _D, n)
    qlo = _vec(w, _QLO, n)
    qhi = _vec(w, _QHI, n)
    for i in range(n):
        qlo[i] = lo[i] - x[i]
        qhi[i] = hi[i] - x[i]
    o = _FHDR + _NVEC * n + n * n
    chol = w[o : o + n * n].reshape((n, n))
    box_qp(
        B,
        g,
        qlo,
        qhi,
        d,
        iw[_IHDR : _IHDR + n],
        iw[_IHDR + n : _IHDR + 2 * n],
        chol,
        _vec(w, _QR, n),
    )
    gd = 0.0
    dmax = 0.0
    for i in range(n):
        gd += g[i] * d[i]
        dmax = max(dmax, abs(d[i]))
    if dmax <= w[_STEPTOL]:
        return _finish(iw, _SMALL_STEP)
    if not gd < 0.0:
        # The QP of a positive-definite model always yields descent unless x is already
        # stationary to rounding; treat that as a failed line search, x is kept.
        return _finish(iw, _LS_FAILED)
    w[_GD] = gd
    w[_ALPHA] = 1.0
    iw[_NBACK] = 0
    for i in range(n):
        xt[i] = min(max(x[i] + d[i], lo[i]), hi[i])
    iw[_PHASE] = _WAIT_TRIAL
    return REQUEST_VALUE_GRADIENT


# --------------------------------------------------------------------------- Python front end


def minimize_box(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    method: str = "sqp",
    hessian: Callable[[np.ndarray], np.ndarray] | None = None,
    hessian_update: str = "model",
    value: Callable[[np.ndarray], float] | None = None,
    max_iterations: int = 5,
    optimality_tolerance: float = 5e-3,
    step_tolerance: float = 1e-4,
    slsqp_ftol: float = 1e-6,
) -> SolveResult:
    """Minimises ``f`` over a box with one of the backends.

    Args:
        fun: ``x -> (f, grad)`` for ``x`` of shape ``(n,)``.
        x0: Initial guess, any shape with ``n`` elements (clipped into the box).
        lower, upper: ``(n,)`` bounds (or broadcastable scalars).
        method: ``"sqp"`` (compiled damped-BFGS / Gauss-Newton SQP), ``"slsqp"`` (SciPy
            SLSQP with ``fun``'s gradient) or ``"slsqp-fd"`` (SLSQP with forward finite
            differences of ``value``).
        hessian: ``x -> (n, n)`` positive-definite Hessian model (e.g. Gauss-Newton) for
            ``"sqp"``; without it ``"sqp"`` runs damped BFGS from the (scaled) identity.
        hessian_update: With ``hessian``: ``"model"`` evaluates it at every iterate,
            ``"bfgs"`` only at ``x0`` to start damped BFGS.
        value: ``x -> f`` for ``"slsqp-fd"``; defaults to ``fun(x)[0]``.
        max_iterations: Iteration cap (all backends).
        optimality_tolerance: Projected-gradient inf-norm tolerance (``"sqp"``).
        step_tolerance: Step inf-norm tolerance (``"sqp"``).
        slsqp_ftol: SLSQP's own stopping tolerance on the objective (SciPy's ``ftol``).

    Returns:
        A :class:`SolveResult`; ``x`` has the shape of ``x0``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if hessian_update not in ("model", "bfgs"):
        raise ValueError(f"hessian_update must be 'model' or 'bfgs', got {hessian_update!r}")
    if hessian is None:
        mode = HESSIAN_BFGS
    else:
        mode = HESSIAN_MODEL if hessian_update == "model" else HESSIAN_BFGS_FROM_MODEL
    shape = np.shape(x0)
    x0 = np.asarray(x0, dtype=np.float64).ravel()
    n = x0.size
    lower = np.broadcast_to(np.asarray(lower, dtype=np.float64), (n,)).copy()
    upper = np.broadcast_to(np.asarray(upper, dtype=np.float64), (n,)).copy()
    if np.any(lower > upper):
        raise ValueError("lower must not exceed upper")
    x0 = np.clip(x0, lower, upper)
    start = time.perf_counter()
    if method == "sqp":
        x, f, iterations, status = _run_sqp(
            fun,
            hessian,
            mode,
            x0,
            lower,
            upper,
            max_iterations,
            optimality_tolerance,
            step_tolerance,
        )
    else:
        x, f, iterations, status = _run_slsqp(
            fun, value, x0, lower, upper, method == "slsqp-fd", max_iterations, slsqp_ftol
        )
    elapsed = time.perf_counter() - start
    x = np.clip(x, lower, upper)
    ok = status != "error" and bool(np.all(np.isfinite(x)))
    return SolveResult(x.reshape(shape), float(f), int(iterations), status, elapsed, ok)


def _run_sqp(fun, hessian, mode, x0, lower, upper, max_iterations, opt_tol, step_tol):
    n = x0.size
    w, iw = sqp_workspace(n)
    x, _, xt, gt, B = sqp_views(w, n)  # numba's views alias the workspace
    request = sqp_start(w, iw, x0, lower, upper, max_iterations, opt_tol, step_tol, mode)
    try:
        while request != REQUEST_DONE:
            if request == REQUEST_VALUE_GRADIENT:
                f, grad = fun(xt.copy())
                gt[:] = np.asarray(grad, dtype=np.float64).ravel()
                request = sqp_continue(w, iw, float(f))
            else:
                B[:, :] = hessian(x.copy())
                request = sqp_continue(w, iw, 0.0)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return x0.copy(), math.nan, 0, "error"
    f, iterations, code, _ = sqp_summary(w, iw)
    return x.copy(), f, iterations, STATUS_NAMES[code]


def _run_slsqp(fun, value, x0, lower, upper, finite_difference, max_iterations, ftol):
    from scipy.optimize import Bounds, minimize  # local: keep SciPy off the hot import path

    options = {"maxiter": int(max_iterations), "ftol": float(ftol)}
    bounds = Bounds(lower, upper)
    try:
        if finite_difference:
            objective = value if value is not None else (lambda x: fun(x)[0])
            res = minimize(objective, x0, jac=None, bounds=bounds, method="SLSQP", options=options)
        else:
            res = minimize(fun, x0, jac=True, bounds=bounds, method="SLSQP", options=options)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return x0.copy(), math.nan, 0, "error"
    status = {0: "converged", 8: "line_search_failed", 9: "max_iterations"}.get(
        int(res.status), "error"
    )
    x = np.asarray(res.x, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        return x0.copy(), math.nan, int(res.nit), "error"
    return x, float(res.fun), int(res.nit), status
