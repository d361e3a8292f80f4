"""Robot i's local DMPC cost ``J_i(V)`` (paper eq. 6-12, section 4.1.3) and its gradient.

Decision variable: ``V`` = ``(H, 3)`` body-frame commands ``[vx, vy, w]`` flattened to
``(3 H,)``. The prediction is the forward-Euler rollout of eq. (12) from the measured pose
``z[0] = z0``; the state is never wrapped, heading *errors* are wrapped to ``[-pi, pi)``.

Summation convention: state terms (formation, consensus, obstacle) are summed over the
predicted states ``h = 1..H`` (``z[0]`` is fixed, it cannot be changed by ``V``); the effort
term over the commands ``h = 0..H-1``; the terminal term is evaluated once at ``z[H]``.

Terms (``p`` position, ``theta`` heading, ``T[h] = anchor[h,:2] + R(anchor[h,2]) offset``, the
slot composed once per problem in :attr:`controllers.problem.LocalProblem.target`):

* formation: ``track * (lambda_f ||p - T||^2 + lambda_ft wrap(theta - theta_anchor)^2)``, with
  ``wrap`` = :func:`vform_model.geometry.wrap_to_pi` in both implementations;
* consensus: ``sum_j lambda_d (||p - p_j|| - d_ref_j)^2 + lambda_theta wrap(theta - theta_j)^2``;
* obstacle: ``sum_m barrier(||p - c_m||)`` (section 4.1.3, see :func:`barrier`);
* separation: ``sum_r sep(||p - q_r|| - e_r)`` over other robots' positions ``q_r[h]``
  (predicted when received, else their measured pose held) and moving obstacles' (predicted
  at constant velocity), a log barrier between ``separation_radius`` and
  ``separation_safety_radius`` (see :func:`separation_barrier`; not in the paper,
  ``separation_weight = 0`` removes it). ``e_r`` (``others_radius``) is how much larger
  than a robot the other one is: 0 for a robot, a disc's radius minus the robot's for a
  moving obstacle, so the barrier keeps the same gap to a disc's surface as to a robot's;
* effort: ``lambda_v sum_h (vx^2 + vy^2) + lambda_w sum_h w^2`` (``lambda_w`` is
  ``effort_turn_weight``, by default ``lambda_v``: the paper's ``lambda_v ||v[h]||^2``);
* terminal: ``(z[H] - z_ref)' Q_f (z[H] - z_ref)`` with ``z_ref = (T[H], theta_anchor[H])``
  and the heading component wrapped. It is kept when ``track`` is False: the paper gives
  second-layer followers "terminal stability" without a formation term, and the slot of
  the robot at the end of the horizon is the only terminal reference it defines.

Two implementations agree to rounding: a readable numpy reference
(:func:`cost_numpy`, :func:`cost_and_grad_numpy`, built on :mod:`vform_model.geometry`'s
Euler rollout and frame rotations, so it checks the kernel against the shared model) and the
compiled hot path (:func:`cost_and_grad`, which can also return a Gauss-Newton Hessian model).
Gradients are exact adjoints (backpropagation through the Euler rollout). The problem data is
:class:`controllers.problem.LocalProblem`; :mod:`controllers.local` solves it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers.config import PARAM_NAMES, DMPCConfig
from controllers.problem import LocalProblem
from vform_model.geometry import body_to_world, euler_rollout, world_to_body, wrap_to_pi

__all__ = [
    "SEPARATION_RHO0",
    "TERM_NAMES",
    "barrier",
    "cost_and_grad",
    "cost_and_grad_numpy",
    "cost_numpy",
    "rollout",
    "separation_barrier",
]

TERM_NAMES = ("formation", "consensus", "obstacle", "effort", "terminal", "separation")

# Indices into DMPCConfig.cost_parameters(), taken from its names so the order lives in
# one place (numba reads these module constants at compile time).
(
    _DT,
    _WF,
    _WFT,
    _WD,
    _WDT,
    _WV,
    _QX,
    _QY,
    _QT,
    _ROBS,
    _RSAFE,
    _MU,
    _COLL,
    _CLIP,
    _RHO0,
    _SEP_R,
    _SEP_SAFE,
    _SEP_MU,
    _WW,
) = (
    PARAM_NAMES.index(name)
    for name in (
        "dt",
        "formation_weight",
        "formation_heading_weight",
        "consensus_distance_weight",
        "consensus_heading_weight",
        "effort_weight",
        "terminal_weight_x",
        "terminal_weight_y",
        "terminal_weight_theta",
        "obstacle_radius",
        "safety_radius",
        "barrier_weight",
        "collision_cost",
        "rho_clip",
        "barrier_smoothing_rho",
        "separation_radius",
        "separation_safety_radius",
        "separation_weight",
        "effort_turn_weight",
    )
)
# Below this rho the separation barrier is continued quadratically: gentler than the
# obstacle barrier's 1e-3, because robots push each other and a near-vertical wall between
# two moving robots makes their coupled solves oscillate.
SEPARATION_RHO0 = 0.1
_TINY = 1e-12  # below this a distance has no direction: its gradient is taken as zero


def rollout(z0: np.ndarray, V: np.ndarray, dt: float) -> np.ndarray:
    """Eq. (12) iterated: ``(H+1, 3)`` predicted states (never wrapped) from ``z0`` under ``V``.

    :func:`vform_model.geometry.euler_rollout` compiled (the same formula in the same order,
    ``z + dt (R(theta) v)``): ~1 us instead of ~50 us at H = 5, and every robot publishes
    one every step.
    """
    V = np.ascontiguousarray(V, dtype=np.float64).reshape(-1, 3)
    z = np.empty((V.shape[0] + 1, 3))
    _rollout_kernel(np.asarray(z0, dtype=np.float64), V, float(dt), z)
    return z


@njit(cache=True, error_model="numpy")
def _rollout_kernel(z0, V, dt, z):
    # Written out, not offset_point: euler_step's order is z + dt (R v), offset_point's
    # would be (z + R (dt v)), which rounds differently.
    z[0, 0], z[0, 1], z[0, 2] = z0[0], z0[1], z0[2]
    for h in range(V.shape[0]):
        c, s = math.cos(z[h, 2]), math.sin(z[h, 2])
        z[h + 1, 0] = z[h, 0] + dt * (c * V[h, 0] - s * V[h, 1])
        z[h + 1, 1] = z[h, 1] + dt * (s * V[h, 0] + c * V[h, 1])
        z[h + 1, 2] = z[h, 2] + dt * V[h, 2]


# --------------------------------------------------------------------------- numpy reference


def barrier(d: np.ndarray, config: DMPCConfig, smooth: bool = False):
    """Log barrier of section 4.1.3 and its derivative with respect to the distance ``d``.

    Paper version (``smooth=False``): ``0`` for ``d >= r_safe``, ``collision_cost`` for
    ``d <= r_obs``, else ``mu * -log(rho)`` with ``rho = (d - r_obs)/(r_safe - r_obs)`` clipped
    to ``[rho_clip, 1 - rho_clip]`` (zero slope where clipped).

    Solver merit (``smooth=True``): identical for ``rho >= rho_0``
    (``barrier_smoothing_rho``, 1e-3: ``d >= r_obs + 1.5 mm`` at Table 1 radii); below it
    ``-log`` is replaced by its second-order Taylor polynomial at ``rho_0`` (C2 there), which
    keeps growing as ``d`` falls through ``r_obs`` so the gradient always points out of the
    obstacle; ``collision_cost`` is *added* for ``d <= r_obs`` so a line search still sees the
    plateau's height and rejects steps onto it.

    Returns:
        ``(value, slope)`` arrays shaped like ``d``.
    """
    d = np.asarray(d, dtype=np.float64)
    width = config.safety_radius - config.obstacle_radius
    mu, clip, rho0 = config.barrier_weight, config.rho_clip, config.barrier_smoothing_rho
    rho = (d - config.obstacle_radius) / width
    rho_c = np.clip(rho, clip, 1.0 - clip)
    value = mu * -np.log(rho_c)
    slope = np.where(rho == rho_c, -mu / (rho_c * width), 0.0)
    inside = d <= config.obstacle_radius
    if smooth:
        t = rho - rho0
        low = rho < rho0
        value = np.where(low, mu * (-math.log(rho0) - t / rho0 + t * t / (2 * rho0**2)), value)
        slope = np.where(low, mu * (-1.0 / rho0 + t / rho0**2) / width, slope)
        value = value + np.where(inside, config.collision_cost, 0.0)
    else:
        value = np.where(inside, config.collision_cost, value)
        slope = np.where(inside, 0.0, slope)
    outside = d >= config.safety_radius
    return np.where(outside, 0.0, value), np.where(outside, 0.0, slope)


def separation_barrier(d: np.ndarray, config: DMPCConfig):
    """Robot-robot separation barrier and its slope with respect to the distance ``d``.

    ``mu_s * -log(rho)`` with ``rho = (d - r_sep) / (r_sep_safe - r_sep)``, zero for
    ``d >= r_sep_safe``, continued by its second-order Taylor polynomial below
    :data:`SEPARATION_RHO0` (so it is finite and C2 everywhere, one definition for the
    reported cost and the solver).

    Returns:
        ``(value, slope)`` arrays shaped like ``d``.
    """
    d = np.asarray(d, dtype=np.float64)
    width = config.separation_safety_radius - config.separation_radius
    mu, rho0 = config.separation_weight, SEPARATION_RHO0
    rho = (d - config.separation_radius) / width
    safe = np.maximum(rho, rho0)
    t = rho - rho0
    value = np.where(
        rho < rho0, mu * (-math.log(rho0) - t / rho0 + t * t / (2 * rho0**2)), mu * -np.log(safe)
    )
    slope = np.where(rho < rho0, mu * (-1.0 / rho0 + t / rho0**2), -mu / safe) / width
    outside = d >= config.separation_safety_radius
    return np.where(outside, 0.0, value), np.where(outside, 0.0, slope)


def cost_and_grad_numpy(
    V: np.ndarray, problem: LocalProblem, smooth: bool = False, want_grad: bool = True
):
    """Reference cost, its adjoint gradient and the named terms.

    Args:
        V: ``(H, 3)`` or ``(3 H,)`` commands.
        problem: The local problem.
        smooth: Use the solver's barrier merit instead of the paper's barrier.
        want_grad: Skip the adjoint sweep when False (``grad`` is then None).

    Returns:
        ``(total, grad (3 H,), terms)`` with ``terms`` keyed by :data:`TERM_NAMES`.
    """
    cfg = problem.config
    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    H, dt = V.shape[0], cfg.dt
    z = euler_rollout(problem.z0, V, dt)
    ref = problem.target
    lam = np.zeros((H + 1, 3))  # dJ/dz[h] from the state terms, h = 1..H
    terms = dict.fromkeys(TERM_NAMES, 0.0)

    if problem.track:
        e = z[1:] - ref[1:]
        e[:, 2] = wrap_to_pi(e[:, 2])
        w = np.array([cfg.formation_weight, cfg.formation_weight, cfg.formation_heading_weight])
        terms["formation"] = float(np.sum(w * e**2))
        lam[1:] += 2 * w * e

    for nbr, d_ref in zip(problem.neighbours, problem.neighbour_distance, strict=True):
        diff = z[1:, :2] - nbr[1:, :2]
        dist = np.linalg.norm(diff, axis=1)
        unit = np.where(dist[:, None] > _TINY, diff / np.maximum(dist, _TINY)[:, None], 0.0)
        eth = wrap_to_pi(z[1:, 2] - nbr[1:, 2])
        terms["consensus"] += float(
            cfg.consensus_distance_weight * np.sum((dist - d_ref) ** 2)
            + cfg.consensus_heading_weight * np.sum(eth**2)
        )
        lam[1:, :2] += 2 * cfg.consensus_distance_weight * (dist - d_ref)[:, None] * unit
        lam[1:, 2] += 2 * cfg.consensus_heading_weight * eth

    if len(problem.obstacles):
        diff = z[1:, None, :2] - problem.obstacles[None, :, :]  # (H, M, 2)
        dist = np.linalg.norm(diff, axis=2)
        value, slope = barrier(dist, cfg, smooth)
        unit = np.where(dist[..., None] > _TINY, diff / np.maximum(dist, _TINY)[..., None], 0.0)
        terms["obstacle"] = float(np.sum(value))
        lam[1:, :2] += np.sum(slope[..., None] * unit, axis=1)

    if len(problem.others):
        diff = z[None, 1:, :2] - problem.others[:, 1:, :2]  # (R, H, 2)
        dist = np.linalg.norm(diff, axis=2)
        value, slope = separation_barrier(dist - problem.others_radius[:, None], cfg)
        unit = np.where(dist[..., None] > _TINY, diff / np.maximum(dist, _TINY)[..., None], 0.0)
        terms["separation"] = float(np.sum(value))
        lam[1:, :2] += np.sum(slope[..., None] * unit, axis=0)

    turn = cfg.effort_weight if cfg.effort_turn_weight is None else cfg.effort_turn_weight
    weights = np.array([cfg.effort_weight, cfg.effort_weight, turn])
    terms["effort"] = float(np.sum(weights * V**2))
    eH = z[H] - ref[H]
    eH[2] = wrap_to_pi(eH[2])
    qf = np.asarray(cfg.terminal_weight)
    terms["terminal"] = float(np.sum(qf * eH**2))
    lam[H] += 2 * qf * eH

    if not want_grad:
        return sum(terms.values()), None, terms
    # Adjoint sweep: mu = dJ/dz[h+1] including every later state's influence. Step h maps
    # (p, theta) to (p + dt R(theta) v, theta + dt w): dV gets dt (R' mu_p, mu_theta), and
    # theta also moves p through dR/dtheta v = R(theta) [-vy, vx].
    grad = 2 * weights * V
    mu = lam[H].copy()
    for h in range(H - 1, -1, -1):
        theta, (vx, vy, _) = z[h, 2], V[h]
        grad[h, :2] += dt * world_to_body(mu[:2], theta)
        grad[h, 2] += dt * mu[2]
        if h >= 1:
            turned = body_to_world(np.array([-vy, vx]), theta)
            mu[2] += dt * (mu[0] * turned[0] + mu[1] * turned[1])
            mu += lam[h]
    return sum(terms.values()), grad.ravel(), terms


def cost_numpy(V: np.ndarray, problem: LocalProblem, smooth: bool = False):
    """Reference cost ``J_i(V)``: ``(total, terms)`` (see :func:`cost_and_grad_numpy`)."""
    total, _, terms = cost_and_grad_numpy(V, problem, smooth, want_grad=False)
    return total, terms


# --------------------------------------------------------------------------- compiled hot path
# One monolithic kernel on purpose: numba passes each array argument as a refcounted struct,
# so a helper called per stage with eight arrays cost more than the maths it did.


@njit(cache=True, error_model="numpy")
def _barrier_scalar(d, p, smooth):
    """``(value, slope, curvature)`` of :func:`barrier` at one distance ``d < r_safe``."""
    width = p[_RSAFE] - p[_ROBS]
    mu = p[_MU]
    rho = (d - p[_ROBS]) / width
    rho0 = p[_RHO0]
    if smooth and rho < rho0:
        t = rho - rho0
        value = mu * (-math.log(rho0) - t / rho0 + t * t / (2.0 * rho0 * rho0))
        if d <= p[_ROBS]:
            value += p[_COLL]
        return value, mu * (-1.0 / rho0 + t / (rho0 * rho0)) / width, mu / (rho0 * width) ** 2
    if d <= p[_ROBS]:
        return p[_COLL], 0.0, 0.0
    if rho < p[_CLIP]:
        return -mu * math.log(p[_CLIP]), 0.0, 0.0
    if rho > 1.0 - p[_CLIP]:
        return -mu * math.log(1.0 - p[_CLIP]), 0.0, 0.0
    return -mu * math.log(rho), -mu / (rho * width), mu / (rho * width) ** 2


@njit(cache=True, error_model="numpy", inline="always")
def _radial(dx, dy, dist, slope, curv):
    """Position gradient and Gauss-Newton curvature ``phi'' n n'`` of a penalty ``phi(|d|)``
    with slope ``phi'`` and curvature ``phi''`` at ``|d| = dist``; zero when ``d`` has no
    direction."""
    if dist <= _TINY:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    ux, uy = dx / dist, dy / dist
    return slope * ux, slope * uy, curv * ux * ux, curv * ux * uy, curv * uy * uy


@njit(cache=True, error_model="numpy")
def _separation_scalar(d, p):
    """``(value, slope, curvature)`` of :func:`separation_barrier` at ``d < r_sep_safe``."""
    width = p[_SEP_SAFE] - p[_SEP_R]
    mu, rho0 = p[_SEP_MU], SEPARATION_RHO0
    rho = (d - p[_SEP_R]) / width
    if rho < rho0:
        t = rho - rho0
        value = mu * (-math.log(rho0) - t / rho0 + t * t / (2.0 * rho0 * rho0))
        return value, mu * (-1.0 / rho0 + t / (rho0 * rho0)) / width, mu / (rho0 * width) ** 2
    return -mu * math.log(rho), -mu / (rho * width), mu / (rho * width) ** 2


@njit(cache=True, error_model="numpy")
def cost_and_grad(
    V,
    z0,
    target,
    track,
    neighbours,
    neighbour_distance,
    obstacles,
    others,
    others_radius,
    params,
    smooth,
    grad,
    terms,
    hess,
):
    """Compiled cost, adjoint gradient and optionally a Gauss-Newton Hessian model.

    Same maths as :func:`cost_and_grad_numpy`. The Hessian model is
    ``sum_h S_h' W_h S_h + 2 lambda_v I`` with ``S_h = dz[h]/dV`` the rollout's forward
    sensitivities and ``W_h`` the state-space curvature: exact ``J'J`` for the least-squares
    terms and the barrier's radial curvature ``phi''(d) n n'`` (its tangential part
    ``phi'(d)/d`` is negative and dropped so the model stays positive definite).

    Args:
        V: ``(3 H,)`` commands.
        z0: ``(3,)`` measured pose.
        target: ``(H+1, 3)`` formation reference ``(T[h], theta_anchor[h])``
            (:attr:`LocalProblem.target`).
        track: Whether the formation term is active.
        neighbours, neighbour_distance, obstacles, others, others_radius: As in
            :class:`LocalProblem`.
        params: ``DMPCConfig.cost_parameters()``.
        smooth: Use the solver's barrier merit (see :func:`barrier`).
        grad: ``(3 H,)`` output gradient.
        terms: ``(6,)`` output, the terms in :data:`TERM_NAMES` order.
        hess: ``(3 H, 3 H)`` output for the Gauss-Newton Hessian model, or an empty
            ``(0, 0)`` array to skip it (one signature keeps numba's compile time down).

    Returns:
        The total cost.
    """
    if terms.shape[0] != 6:
        raise ValueError("terms must have one slot per name in TERM_NAMES (6)")
    n = V.size
    H = n // 3
    p = params
    dt = p[_DT]
    z = np.empty((H + 1, 3))
    cs = np.empty((H, 2))
    lam = np.empty((H + 1, 3))
    for k in range(6):
        terms[k] = 0.0
    z[0, 0], z[0, 1], z[0, 2] = z0[0], z0[1], z0[2]
    for h in range(H):
        # The rollout of _rollout_kernel, inline: the adjoint sweep reuses cos and sin.
        c, s = math.cos(z[h, 2]), math.sin(z[h, 2])
        cs[h, 0], cs[h, 1] = c, s
        vx, vy, w = V[3 * h], V[3 * h + 1], V[3 * h + 2]
        z[h + 1, 0] = z[h, 0] + dt * (c * vx - s * vy)
        z[h + 1, 1] = z[h, 1] + dt * (s * vx + c * vy)
        z[h + 1, 2] = z[h, 2] + dt * w
        if p[_WW] == p[_WV]:  # the paper's one weight: summed as it always was
            terms[3] += p[_WV] * (vx * vx + vy * vy + w * w)
        else:
            terms[3] += p[_WV] * (vx * vx + vy * vy) + p[_WW] * w * w
    want_hess = hess.shape[0] > 0
    S = np.zeros((3, n if want_hess else 0))
    if want_hess:
        hess[:, :] = 0.0
    rs2 = p[_RSAFE] * p[_RSAFE]
    ss2 = p[_SEP_SAFE] * p[_SEP_SAFE]
    separate = p[_SEP_MU] > 0.0
    for h in range(1, H + 1):
        x, y, th = z[h, 0], z[h, 1], z[h, 2]
        gx = gy = gt = wxx = wxy = wyy = wtt = 0.0
        ex, ey, et = x - target[h, 0], y - target[h, 1], wrap_to_pi(th - target[h, 2])
        if track:
            terms[0] += p[_WF] * (ex * ex + ey * ey) + p[_WFT] * et * et
            gx, gy, gt = 2.0 * p[_WF] * ex, 2.0 * p[_WF] * ey, 2.0 * p[_WFT] * et
            wxx, wyy, wtt = 2.0 * p[_WF], 2.0 * p[_WF], 2.0 * p[_WFT]
        if h == H:
            terms[4] = p[_QX] * ex * ex + p[_QY] * ey * ey + p[_QT] * et * et
            gx += 2.0 * p[_QX] * ex
            gy += 2.0 * p[_QY] * ey
            gt += 2.0 * p[_QT] * et
            wxx += 2.0 * p[_QX]
            wyy += 2.0 * p[_QY]
            wtt += 2.0 * p[_QT]
        for j in range(neighbours.shape[0]):
            dx, dy = x - neighbours[j, h, 0], y - neighbours[j, h, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            e = dist - neighbour_distance[j]
            ejt = wrap_to_pi(th - neighbours[j, h, 2])
            terms[1] += p[_WD] * e * e + p[_WDT] * ejt * ejt
            gt += 2.0 * p[_WDT] * ejt
            wtt += 2.0 * p[_WDT]
            if dist > _TINY:
                ux, uy = dx / dist, dy / dist
                gx += 2.0 * p[_WD] * e * ux
                gy += 2.0 * p[_WD] * e * uy
                wxx += 2.0 * p[_WD] * ux * ux
                wxy += 2.0 * p[_WD] * ux * uy
                wyy += 2.0 * p[_WD] * uy * uy
        for m in range(obstacles.shape[0]):
            dx, dy = x - obstacles[m, 0], y - obstacles[m, 1]
            d2 = dx * dx + dy * dy
            if d2 >= rs2:
                continue  # most cells are beyond r_safe: skip the sqrt and the log
            dist = math.sqrt(d2)
            value, slope, curv = _barrier_scalar(dist, p, smooth)
            terms[2] += value
            ax, ay, axx, axy, ayy = _radial(dx, dy, dist, slope, curv)
            gx, gy, wxx, wxy, wyy = gx + ax, gy + ay, wxx + axx, wxy + axy, wyy + ayy
        for r in range(others.shape[0] if separate else 0):
            dx, dy = x - others[r, h, 0], y - others[r, h, 1]
            d2 = dx * dx + dy * dy
            extra = others_radius[r]
            reach = p[_SEP_SAFE] + extra
            if d2 >= (ss2 if extra == 0.0 else reach * reach):
                continue
            dist = math.sqrt(d2)
            # The barrier is in the gap's terms; its gradient points along dist's, the same.
            value, slope, curv = _separation_scalar(dist - extra, p)
            terms[5] += value
            ax, ay, axx, axy, ayy = _radial(dx, dy, dist, slope, curv)
            gx, gy, wxx, wxy, wyy = gx + ax, gy + ay, wxx + axx, wxy + axy, wyy + ayy
        lam[h, 0], lam[h, 1], lam[h, 2] = gx, gy, gt
        if want_hess:
            # S_h = A S_{h-1} + B E_{h-1}; then add S_h' W_h S_h on the non-zero block.
            c, s = cs[h - 1, 0], cs[h - 1, 1]
            vx, vy = V[3 * h - 3], V[3 * h - 2]
            ax, ay = dt * (-s * vx - c * vy), dt * (c * vx - s * vy)
            for k in range(3 * h - 3):
                S[0, k] += ax * S[2, k]
                S[1, k] += ay * S[2, k]
            S[0, 3 * h - 3], S[0, 3 * h - 2] = dt * c, -dt * s
            S[1, 3 * h - 3], S[1, 3 * h - 2] = dt * s, dt * c
            S[2, 3 * h - 1] = dt
            for a in range(3 * h):
                ra = wxx * S[0, a] + wxy * S[1, a]
                rb = wxy * S[0, a] + wyy * S[1, a]
                rc = wtt * S[2, a]
                for b in range(a, 3 * h):
                    hess[a, b] += ra * S[0, b] + rb * S[1, b] + rc * S[2, b]
    # Adjoint sweep: (m0, m1, m2) = dJ/dz[h+1] including every later state's influence.
    m0, m1, m2 = lam[H, 0], lam[H, 1], lam[H, 2]
    for h in range(H - 1, -1, -1):
        c, s = cs[h, 0], cs[h, 1]
        vx, vy = V[3 * h], V[3 * h + 1]
        grad[3 * h] = dt * (c * m0 + s * m1) + 2.0 * p[_WV] * vx
        grad[3 * h + 1] = dt * (-s * m0 + c * m1) + 2.0 * p[_WV] * vy
        grad[3 * h + 2] = dt * m2 + 2.0 * p[_WW] * V[3 * h + 2]
        if h >= 1:
            m2 += dt * (m0 * (-s * vx - c * vy) + m1 * (c * vx - s * vy)) + lam[h, 2]
            m0 += lam[h, 0]
            m1 += lam[h, 1]
    if want_hess:
        for a in range(n):
            hess[a, a] += 2.0 * (p[_WW] if a % 3 == 2 else p[_WV]) + 1e-9  # PD even at 0
            for b in range(a + 1, n):
                hess[b, a] = hess[a, b]
    return terms[0] + terms[1] + terms[2] + terms[3] + terms[4] + terms[5]
