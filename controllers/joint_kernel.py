"""The joint cost and its exact gradient, compiled: what the centralised solver evaluates.

Same maths as :func:`controllers.joint_cost.joint_cost` (the readable numpy reference the
tests compare it with), written as scalar loops so one evaluation of a five-robot joint
problem costs tens of microseconds instead of the reference's numpy overhead. The barrier
values and slopes are those of :func:`controllers.cost.barrier` and
:func:`controllers.cost.separation_barrier`, computed here from the packed parameters
(:meth:`controllers.DMPCConfig.cost_parameters`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The kernel reads the packed parameter vector by the cost kernel's own indices (one table).
from controllers.cost import (
    _CLIP,
    _COLL,
    _DT,
    _MU,
    _QT,
    _QX,
    _QY,
    _RHO0,
    _ROBS,
    _RSAFE,
    _SEP_MU,
    _SEP_R,
    _SEP_SAFE,
    _TINY,
    _WD,
    _WDT,
    _WF,
    _WFT,
    _WV,
    _WW,
    SEPARATION_RHO0,
)
from controllers.joint_cost import JointProblem
from vform_model.geometry import wrap_to_pi

__all__ = ["joint_arrays", "joint_cost_and_grad", "joint_gauss_newton_kernel"]


def joint_arrays(problem: JointProblem) -> tuple:
    """The arguments of :func:`joint_cost_and_grad` between ``V`` and ``smooth``."""
    return (
        problem.z0,
        problem.parent,
        problem.anchor,
        problem.offset,
        problem.track,
        problem.consensus,
        problem.consensus_distance,
        problem.obstacles,
        problem.separation,
        problem.fixed_owner,
        problem.fixed_states,
        problem.fixed_radius,
        problem.config._packed_parameters,
    )


@njit(cache=True, error_model="numpy")
def _barrier(d, p, smooth):
    """``(value, slope)`` of :func:`controllers.cost.barrier` at ``d < r_safe``."""
    width = p[_RSAFE] - p[_ROBS]
    mu, rho0 = p[_MU], p[_RHO0]
    rho = (d - p[_ROBS]) / width
    if smooth and rho < rho0:
        t = rho - rho0
        value = mu * (-math.log(rho0) - t / rho0 + t * t / (2.0 * rho0 * rho0))
        if d <= p[_ROBS]:
            value += p[_COLL]
        return value, mu * (-1.0 / rho0 + t / (rho0 * rho0)) / width
    if d <= p[_ROBS]:
        return p[_COLL], 0.0
    if rho < p[_CLIP]:
        return -mu * math.log(p[_CLIP]), 0.0
    if rho > 1.0 - p[_CLIP]:
        return -mu * math.log(1.0 - p[_CLIP]), 0.0
    return -mu * math.log(rho), -mu / (rho * width)


@njit(cache=True, error_model="numpy")
def _separation(d, p):
    """``(value, slope)`` of :func:`controllers.cost.separation_barrier` (0 beyond safe)."""
    if d >= p[_SEP_SAFE]:
        return 0.0, 0.0
    width = p[_SEP_SAFE] - p[_SEP_R]
    mu, rho0 = p[_SEP_MU], SEPARATION_RHO0
    rho = (d - p[_SEP_R]) / width
    if rho < rho0:
        t = rho - rho0
        value = mu * (-math.log(rho0) - t / rho0 + t * t / (2.0 * rho0 * rho0))
        return value, mu * (-1.0 / rho0 + t / (rho0 * rho0)) / width
    return -mu * math.log(rho), -mu / (rho * width)


@njit(cache=True, error_model="numpy")
def joint_cost_and_grad(
    V,
    z0,
    parent,
    anchor,
    offset,
    track,
    consensus,
    consensus_distance,
    obstacles,
    separation,
    fixed_owner,
    fixed_states,
    fixed_radius,
    params,
    smooth,
    grad,
    terms,
):
    """Joint cost (returned), gradient into ``grad`` ``(3 H N,)`` and every robot's terms
    into ``terms`` ``(N, 6)`` (:data:`controllers.cost.TERM_NAMES` order).

    Args: as :class:`controllers.joint_cost.JointProblem` (:func:`joint_arrays`), ``V``
    the ``(3 H N,)`` commands, ``smooth`` the solver's barrier merit.
    """
    p = params
    N = z0.shape[0]
    H = V.size // (3 * N)
    dt = p[_DT]
    z = np.empty((N, H + 1, 3))
    lam = np.zeros((N, H + 1, 3))
    terms[:, :] = 0.0
    for i in range(N):
        z[i, 0, 0], z[i, 0, 1], z[i, 0, 2] = z0[i, 0], z0[i, 1], z0[i, 2]
        for h in range(H):
            k = 3 * (i * H + h)
            vx, vy, w = V[k], V[k + 1], V[k + 2]
            c, s = math.cos(z[i, h, 2]), math.sin(z[i, h, 2])
            z[i, h + 1, 0] = z[i, h, 0] + dt * (c * vx - s * vy)
            z[i, h + 1, 1] = z[i, h, 1] + dt * (s * vx + c * vy)
            z[i, h + 1, 2] = z[i, h, 2] + dt * w
            if p[_WW] == p[_WV]:
                terms[i, 3] += p[_WV] * (vx * vx + vy * vy + w * w)
            else:
                terms[i, 3] += p[_WV] * (vx * vx + vy * vy) + p[_WW] * w * w
    # Formation and terminal: robot i against its anchor's slot (the anchor moves too).
    for i in range(N):
        a = parent[i]
        for h in range(1, H + 1):
            if a >= 0:
                ax, ay, at = z[a, h, 0], z[a, h, 1], z[a, h, 2]
            else:
                ax, ay, at = anchor[i, h, 0], anchor[i, h, 1], anchor[i, h, 2]
            c, s = math.cos(at), math.sin(at)
            rx = c * offset[i, 0] - s * offset[i, 1]
            ry = s * offset[i, 0] + c * offset[i, 1]
            ex, ey = z[i, h, 0] - (ax + rx), z[i, h, 1] - (ay + ry)
            et = wrap_to_pi(z[i, h, 2] - at)
            gx = gy = gt = 0.0
            if track[i]:
                terms[i, 0] += p[_WF] * (ex * ex + ey * ey) + p[_WFT] * et * et
                gx, gy, gt = 2.0 * p[_WF] * ex, 2.0 * p[_WF] * ey, 2.0 * p[_WFT] * et
            if h == H:
                terms[i, 4] = p[_QX] * ex * ex + p[_QY] * ey * ey + p[_QT] * et * et
                gx += 2.0 * p[_QX] * ex
                gy += 2.0 * p[_QY] * ey
                gt += 2.0 * p[_QT] * et
            lam[i, h, 0] += gx
            lam[i, h, 1] += gy
            lam[i, h, 2] += gt
            if a >= 0:
                lam[a, h, 0] -= gx
                lam[a, h, 1] -= gy
                lam[a, h, 2] += gx * ry - gy * rx - gt
    for q in range(consensus.shape[0]):
        i, j = consensus[q, 0], consensus[q, 1]
        for h in range(1, H + 1):
            dx, dy = z[i, h, 0] - z[j, h, 0], z[i, h, 1] - z[j, h, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            e = dist - consensus_distance[q]
            eth = wrap_to_pi(z[i, h, 2] - z[j, h, 2])
            terms[i, 1] += p[_WD] * e * e + p[_WDT] * eth * eth
            gx = gy = 0.0
            if dist > _TINY:
                gx, gy = 2.0 * p[_WD] * e * dx / dist, 2.0 * p[_WD] * e * dy / dist
            gt = 2.0 * p[_WDT] * eth
            lam[i, h, 0] += gx
            lam[i, h, 1] += gy
            lam[i, h, 2] += gt
            lam[j, h, 0] -= gx
            lam[j, h, 1] -= gy
            lam[j, h, 2] -= gt
    rs2 = p[_RSAFE] * p[_RSAFE]
    for i in range(N):
        for h in range(1, H + 1):
            for m in range(obstacles.shape[1]):
                dx, dy = z[i, h, 0] - obstacles[i, m, 0], z[i, h, 1] - obstacles[i, m, 1]
                d2 = dx * dx + dy * dy
                if d2 >= rs2:
                    continue
                dist = math.sqrt(d2)
                value, slope = _barrier(dist, p, smooth)
                terms[i, 2] += value
                if dist > _TINY:
                    lam[i, h, 0] += slope * dx / dist
                    lam[i, h, 1] += slope * dy / dist
    separate = p[_SEP_MU] > 0.0
    for q in range(separation.shape[0] if separate else 0):
        i, j = separation[q, 0], separation[q, 1]
        for h in range(1, H + 1):
            dx, dy = z[i, h, 0] - z[j, h, 0], z[i, h, 1] - z[j, h, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            value, slope = _separation(dist, p)
            terms[i, 5] += value
            if dist > _TINY and slope != 0.0:
                gx, gy = slope * dx / dist, slope * dy / dist
                lam[i, h, 0] += gx
                lam[i, h, 1] += gy
                lam[j, h, 0] -= gx
                lam[j, h, 1] -= gy
    for r in range(fixed_owner.shape[0] if separate else 0):
        i = fixed_owner[r]
        for h in range(1, H + 1):
            dx, dy = z[i, h, 0] - fixed_states[r, h, 0], z[i, h, 1] - fixed_states[r, h, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            value, slope = _separation(dist - fixed_radius[r], p)
            terms[i, 5] += value
            if dist > _TINY and slope != 0.0:
                lam[i, h, 0] += slope * dx / dist
                lam[i, h, 1] += slope * dy / dist
    # Adjoint sweep per robot: (m0, m1, m2) = dJ/dz[i, h+1] with every later state's pull.
    for i in range(N):
        m0, m1, m2 = lam[i, H, 0], lam[i, H, 1], lam[i, H, 2]
        for h in range(H - 1, -1, -1):
            k = 3 * (i * H + h)
            c, s = math.cos(z[i, h, 2]), math.sin(z[i, h, 2])
            vx, vy = V[k], V[k + 1]
            grad[k] = dt * (c * m0 + s * m1) + 2.0 * p[_WV] * vx
            grad[k + 1] = dt * (-s * m0 + c * m1) + 2.0 * p[_WV] * vy
            grad[k + 2] = dt * m2 + 2.0 * p[_WW] * V[k + 2]
            if h >= 1:
                m2 += dt * (m0 * (-s * vx - c * vy) + m1 * (c * vx - s * vy)) + lam[i, h, 2]
                m0 += lam[i, h, 0]
                m1 += lam[i, h, 1]
    total = 0.0
    for i in range(N):
        for k in range(6):
            total += terms[i, k]
    return total


@njit(cache=True, error_model="numpy")
def _barrier_curvature(d, p):
    """The smooth barrier's curvature ``phi''(d)`` at ``d < r_safe`` (the solver's model)."""
    width = p[_RSAFE] - p[_ROBS]
    rho = (d - p[_ROBS]) / width
    if rho < p[_RHO0]:
        return p[_MU] / (p[_RHO0] * width) ** 2
    if rho > 1.0 - p[_CLIP]:
        return 0.0
    return p[_MU] / (rho * width) ** 2


@njit(cache=True, error_model="numpy")
def _separation_curvature(d, p):
    if d >= p[_SEP_SAFE]:
        return 0.0
    width = p[_SEP_SAFE] - p[_SEP_R]
    rho = max((d - p[_SEP_R]) / width, SEPARATION_RHO0)
    return p[_SEP_MU] / (rho * width) ** 2


@njit(cache=True, error_model="numpy")
def _add_block(out, S, i, j, h, B, scale, T):
    """``out[block i, block j] += scale * S[i, h]' B S[j, h]`` (columns past 3 h are zero;
    ``T``: ``(3, 3 H)`` scratch)."""
    H3 = S.shape[3]
    k_end = min(3 * h, H3)
    for a in range(3):
        for k in range(k_end):
            acc = 0.0
            for b in range(3):
                acc += B[a, b] * S[j, h, b, k]
            T[a, k] = scale * acc
    for m in range(k_end):
        for k in range(k_end):
            acc = 0.0
            for a in range(3):
                acc += S[i, h, a, m] * T[a, k]
            out[i * H3 + m, j * H3 + k] += acc


@njit(cache=True, error_model="numpy")
def _radial_block(B, dx, dy, dist, curv):
    B[:, :] = 0.0
    if dist > _TINY:
        ux, uy = dx / dist, dy / dist
        B[0, 0], B[0, 1], B[1, 0], B[1, 1] = (
            curv * ux * ux,
            curv * ux * uy,
            curv * ux * uy,
            curv * uy * uy,
        )


@njit(cache=True, error_model="numpy")
def joint_gauss_newton_kernel(
    V,
    z0,
    parent,
    anchor,
    offset,
    track,
    consensus,
    consensus_distance,
    obstacles,
    separation,
    fixed_owner,
    fixed_states,
    fixed_radius,
    params,
    out,
):
    """:func:`controllers.joint_cost.joint_gauss_newton` compiled, into ``out`` ``(3 H N,
    3 H N)``; arguments as :func:`joint_cost_and_grad`."""
    p = params
    N = z0.shape[0]
    H = V.size // (3 * N)
    H3 = 3 * H
    dt = p[_DT]
    z = np.empty((N, H + 1, 3))
    S = np.zeros((N, H + 1, 3, H3))
    for i in range(N):
        z[i, 0, 0], z[i, 0, 1], z[i, 0, 2] = z0[i, 0], z0[i, 1], z0[i, 2]
        for h in range(H):
            k = 3 * (i * H + h)
            vx, vy, w = V[k], V[k + 1], V[k + 2]
            c, s = math.cos(z[i, h, 2]), math.sin(z[i, h, 2])
            z[i, h + 1, 0] = z[i, h, 0] + dt * (c * vx - s * vy)
            z[i, h + 1, 1] = z[i, h, 1] + dt * (s * vx + c * vy)
            z[i, h + 1, 2] = z[i, h, 2] + dt * w
            ax, ay = dt * (-s * vx - c * vy), dt * (c * vx - s * vy)
            for col in range(H3):
                S[i, h + 1, 0, col] = S[i, h, 0, col] + ax * S[i, h, 2, col]
                S[i, h + 1, 1, col] = S[i, h, 1, col] + ay * S[i, h, 2, col]
                S[i, h + 1, 2, col] = S[i, h, 2, col]
            S[i, h + 1, 0, 3 * h] += dt * c
            S[i, h + 1, 0, 3 * h + 1] -= dt * s
            S[i, h + 1, 1, 3 * h] += dt * s
            S[i, h + 1, 1, 3 * h + 1] += dt * c
            S[i, h + 1, 2, 3 * h + 2] += dt
    out[:, :] = 0.0
    T = np.empty((3, H3))
    B = np.zeros((3, 3))
    W = np.zeros((3, 3))
    Jp = np.zeros((3, 3))
    WJ = np.zeros((3, 3))
    JW = np.zeros((3, 3))
    JWJ = np.zeros((3, 3))
    for i in range(N):
        a = parent[i]
        for h in range(1, H + 1):
            W[:, :] = 0.0
            if track[i]:
                W[0, 0], W[1, 1], W[2, 2] = 2.0 * p[_WF], 2.0 * p[_WF], 2.0 * p[_WFT]
            if h == H:
                W[0, 0] += 2.0 * p[_QX]
                W[1, 1] += 2.0 * p[_QY]
                W[2, 2] += 2.0 * p[_QT]
            _add_block(out, S, i, i, h, W, 1.0, T)
            if a < 0:
                continue
            at = z[a, h, 2]
            c, s = math.cos(at), math.sin(at)
            rx = c * offset[i, 0] - s * offset[i, 1]
            ry = s * offset[i, 0] + c * offset[i, 1]
            Jp[:, :] = 0.0
            Jp[0, 0], Jp[1, 1], Jp[2, 2] = -1.0, -1.0, -1.0
            Jp[0, 2], Jp[1, 2] = ry, -rx
            for r in range(3):
                for q in range(3):
                    WJ[r, q] = W[r, r] * Jp[r, q]
                    JW[q, r] = Jp[r, q] * W[r, r]
            for r in range(3):
                for q in range(3):
                    acc = 0.0
                    for m in range(3):
                        acc += Jp[m, r] * W[m, m] * Jp[m, q]
                    JWJ[r, q] = acc
            _add_block(out, S, i, a, h, WJ, 1.0, T)
            _add_block(out, S, a, i, h, JW, 1.0, T)
            _add_block(out, S, a, a, h, JWJ, 1.0, T)
    for q in range(consensus.shape[0]):
        i, j = consensus[q, 0], consensus[q, 1]
        for h in range(1, H + 1):
            dx, dy = z[i, h, 0] - z[j, h, 0], z[i, h, 1] - z[j, h, 1]
            _radial_block(B, dx, dy, math.sqrt(dx * dx + dy * dy), 2.0 * p[_WD])
            B[2, 2] = 2.0 * p[_WDT]
            _add_block(out, S, i, i, h, B, 1.0, T)
            _add_block(out, S, j, j, h, B, 1.0, T)
            _add_block(out, S, i, j, h, B, -1.0, T)
            _add_block(out, S, j, i, h, B, -1.0, T)
    rs2 = p[_RSAFE] * p[_RSAFE]
    acc_b = np.zeros((3, 3))
    for i in range(N):
        for h in range(1, H + 1):
            acc_b[:, :] = 0.0
            for m in range(obstacles.shape[1]):
                dx, dy = z[i, h, 0] - obstacles[i, m, 0], z[i, h, 1] - obstacles[i, m, 1]
                d2 = dx * dx + dy * dy
                if d2 >= rs2:
                    continue
                dist = math.sqrt(d2)
                _radial_block(B, dx, dy, dist, _barrier_curvature(dist, p))
                acc_b += B
            _add_block(out, S, i, i, h, acc_b, 1.0, T)
    separate = p[_SEP_MU] > 0.0
    for q in range(separation.shape[0] if separate else 0):
        i, j = separation[q, 0], separation[q, 1]
        for h in range(1, H + 1):
            dx, dy = z[i, h, 0] - z[j, h, 0], z[i, h, 1] - z[j, h, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            curv = _separation_curvature(dist, p)
            if curv == 0.0:
                continue
            _radial_block(B, dx, dy, dist, curv)
            _add_block(out, S, i, i, h, B, 1.0, T)
            _add_block(out, S, j, j, h, B, 1.0, T)
            _add_block(out, S, i, j, h, B, -1.0, T)
            _add_block(out, S, j, i, h, B, -1.0, T)
    for r in range(fixed_owner.shape[0] if separate else 0):
        i = fixed_owner[r]
        for h in range(1, H + 1):
            dx, dy = z[i, h, 0] - fixed_states[r, h, 0], z[i, h, 1] - fixed_states[r, h, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            curv = _separation_curvature(dist - fixed_radius[r], p)
            if curv == 0.0:
                continue
            _radial_block(B, dx, dy, dist, curv)
            _add_block(out, S, i, i, h, B, 1.0, T)
    n = out.shape[0]
    for r in range(n):
        for q in range(r + 1, n):
            mean = 0.5 * (out[r, q] + out[q, r])
            out[r, q] = mean
            out[q, r] = mean
        out[r, r] += 2.0 * (p[_WW] if r % 3 == 2 else p[_WV]) + 1e-9
