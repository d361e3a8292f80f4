"""The centralised MPC's joint cost: every robot's local cost on one joint rollout.

Decision variable: ``V`` = ``(N, H, 3)`` body-frame commands of all ``N`` robots, flattened
to ``(3 H N,)`` robot by robot (robot ``i``'s block is ``V[i].ravel()``, the local
problem's layout). Every robot is rolled out by eq. (12) from its measured pose, and the
joint cost is the sum over robots of the *same* local cost :mod:`controllers.cost` defines
(formation, consensus, obstacle barrier, separation, effort, terminal), with one
difference: whatever the distributed robot takes from a message — its virtual leader's
predicted states (its formation and terminal targets), its consensus neighbours' states,
the predicted states of the nearby robots its separation term keeps away from — is here
the other robot's state in the *same* joint rollout. So every pairwise term is known
exactly, and its gradient reaches both robots: the cross terms.

What stays fixed is what no robot decides: the leader's reference, the moving obstacles'
constant-velocity predictions and the poses of failed robots (``fixed_*``).

The gradient is exact (adjoint of every robot's rollout, with the pairwise terms' state
gradients accumulated on both robots); :func:`joint_gauss_newton` is the Gauss-Newton
model that starts the damped BFGS, like the local solver's. Numpy, vectorised over robots
and stages: one evaluation costs about as much as a few compiled local ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controllers.config import DMPCConfig
from controllers.cost import SEPARATION_RHO0, TERM_NAMES, barrier, separation_barrier
from controllers.problem import LocalProblem
from vform_model.geometry import wrap_to_pi

__all__ = ["JointProblem", "joint_cost", "joint_gauss_newton", "joint_rollout"]

_TINY = 1e-12  # as controllers.cost: below it a distance has no direction
_FAR = 1e9  # padding of obstacle rows: far beyond any barrier, finite for the arithmetic


def _pairs(pairs, name: str, n: int) -> np.ndarray:
    arr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if arr.size and (arr.min() < 0 or arr.max() >= n or np.any(arr[:, 0] == arr[:, 1])):
        raise ValueError(f"JointProblem.{name}: pairs must name two different robots of {n}")
    return arr


@dataclass(frozen=True, eq=False)
class JointProblem:
    """Data of the joint problem at one control step (float64 arrays, treat as immutable).

    Attributes:
        config: Cost parameters, shared by every robot.
        z0: ``(N, 3)`` measured poses.
        parent: ``(N,)`` the robot whose predicted states are robot ``i``'s anchor, or -1
            where the anchor is fixed (``anchor[i]``: the leader's reference).
        anchor: ``(N, H+1, 3)`` fixed anchors (rows of robots with a parent are unused).
        offset: ``(N, 2)`` each robot's slot in its anchor's body frame.
        track: ``(N,)`` whether its formation term is active.
        consensus: ``(P, 2)`` pairs ``(i, j)``: robot ``i``'s consensus term with robot ``j``.
        consensus_distance: ``(P,)`` their desired distances [map units].
        obstacles: ``(N, M, 2)`` each robot's selected obstacle cells (padded far away).
        separation: ``(Q, 2)`` pairs ``(i, j)``: robot ``i``'s separation term with robot
            ``j`` (the nearby robots its sensor sees).
        fixed_owner: ``(R,)`` whose separation term each fixed other is in.
        fixed_states: ``(R, H+1, 3)`` fixed others' positions over the horizon (moving
            obstacles predicted, failed robots held).
        fixed_radius: ``(R,)`` how much larger than a robot each is [map units].
    """

    config: DMPCConfig
    z0: np.ndarray
    parent: np.ndarray
    anchor: np.ndarray
    offset: np.ndarray
    track: np.ndarray
    consensus: np.ndarray
    consensus_distance: np.ndarray
    obstacles: np.ndarray
    separation: np.ndarray
    fixed_owner: np.ndarray
    fixed_states: np.ndarray
    fixed_radius: np.ndarray

    @property
    def num_robots(self) -> int:
        return self.z0.shape[0]

    @classmethod
    def from_local(
        cls,
        problems: Sequence[LocalProblem],
        parent: Sequence[int],
        consensus: Sequence[Sequence[int]],
        separation: Sequence[Sequence[int]],
    ) -> JointProblem:
        """The joint problem of every robot's local problem, with the messages replaced by
        the joint rollout.

        Args:
            problems: Robot ``i``'s :class:`LocalProblem` (its pose, anchor for the leader,
                offset, track flag, neighbour distances, selected obstacles; its
                ``others`` must be only the fixed ones: moving obstacles, failed robots).
            parent: Robot ``i``'s anchor robot, -1 for a fixed anchor (its problem's).
            consensus: Robot ``i``'s consensus neighbours, in the order of its problem's
                ``neighbours`` rows (which are ignored).
            separation: The robots robot ``i``'s separation term keeps away from.
        """
        n = len(problems)
        if not n or len(parent) != n or len(consensus) != n or len(separation) != n:
            raise ValueError(
                "JointProblem.from_local: one parent, consensus and separation list per robot"
            )
        cfg = problems[0].config
        H = cfg.horizon
        anchor = np.stack([p.anchor for p in problems])
        m = max(1, max(len(p.obstacles) for p in problems))
        obstacles = np.full((n, m, 2), _FAR)
        for i, p in enumerate(problems):
            obstacles[i, : len(p.obstacles)] = p.obstacles
            if len(consensus[i]) != len(p.neighbour_distance):
                raise ValueError(
                    f"JointProblem.from_local: robot {i}: consensus list and problem differ"
                )
        owner, states, radius = [], [], []
        for i, p in enumerate(problems):
            owner += [i] * len(p.others)
            states += list(p.others)
            radius += list(p.others_radius)
        return cls(
            cfg,
            np.stack([p.z0 for p in problems]),
            np.asarray(parent, dtype=np.int64),
            anchor,
            np.stack([p.offset for p in problems]),
            np.array([p.track for p in problems], dtype=bool),
            _pairs([(i, j) for i in range(n) for j in consensus[i]], "consensus", n),
            np.concatenate([p.neighbour_distance for p in problems]),
            obstacles,
            _pairs([(i, j) for i in range(n) for j in separation[i]], "separation", n),
            np.asarray(owner, dtype=np.int64),
            np.array(states, dtype=float).reshape(len(owner), H + 1, 3),
            np.asarray(radius, dtype=float),
        )


def joint_rollout(z0: np.ndarray, V: np.ndarray, dt: float) -> np.ndarray:
    """``(N, H+1, 3)`` every robot's eq. (12) rollout (the kernel's formula and order)."""
    N, H = V.shape[0], V.shape[1]
    z = np.empty((N, H + 1, 3))
    z[:, 0] = z0
    for h in range(H):
        c, s = np.cos(z[:, h, 2]), np.sin(z[:, h, 2])
        z[:, h + 1, 0] = z[:, h, 0] + dt * (c * V[:, h, 0] - s * V[:, h, 1])
        z[:, h + 1, 1] = z[:, h, 1] + dt * (s * V[:, h, 0] + c * V[:, h, 1])
        z[:, h + 1, 2] = z[:, h, 2] + dt * V[:, h, 2]
    return z


def _anchors(problem: JointProblem, z: np.ndarray):
    """Every robot's anchor states and slot targets ``(T_x, T_y)`` over the horizon."""
    follow = problem.parent >= 0
    anchor = problem.anchor.copy()
    anchor[follow] = z[problem.parent[follow]]
    c, s = np.cos(anchor[..., 2]), np.sin(anchor[..., 2])
    ox, oy = problem.offset[:, 0:1], problem.offset[:, 1:2]
    tx = anchor[..., 0] + c * ox - s * oy
    ty = anchor[..., 1] + s * ox + c * oy
    return anchor, tx, ty


def _units(diff: np.ndarray):
    dist = np.linalg.norm(diff, axis=-1)
    unit = np.where(dist[..., None] > _TINY, diff / np.maximum(dist, _TINY)[..., None], 0.0)
    return dist, unit


def _weights(cfg: DMPCConfig) -> np.ndarray:
    turn = cfg.effort_weight if cfg.effort_turn_weight is None else cfg.effort_turn_weight
    return np.array([cfg.effort_weight, cfg.effort_weight, turn])


def joint_cost(V: np.ndarray, problem: JointProblem, smooth: bool = False, want_grad: bool = True):
    """The joint cost, its exact gradient and every robot's terms.

    Args:
        V: ``(N, H, 3)`` or ``(3 H N,)`` commands.
        problem: The joint problem.
        smooth: The solver's barrier merit instead of the paper's (see
            :func:`controllers.cost.barrier`).
        want_grad: Skip the adjoint sweep when False (``grad`` is then None).

    Returns:
        ``(total, grad (3 H N,), terms (N, 6))``, ``terms[i]`` robot ``i``'s local terms in
        :data:`controllers.cost.TERM_NAMES` order, evaluated on the joint rollout.
    """
    cfg = problem.config
    N, H, dt = problem.num_robots, cfg.horizon, cfg.dt
    V = np.asarray(V, dtype=np.float64).reshape(N, H, 3)
    z = joint_rollout(problem.z0, V, dt)
    anchor, tx, ty = _anchors(problem, z)
    terms = np.zeros((N, len(TERM_NAMES)))
    lam = np.zeros((N, H + 1, 3))  # dJ/dz[i, h], h = 1..H

    # Formation and terminal: robot i against its anchor's slot; the anchor moves too.
    ex, ey = z[:, :, 0] - tx, z[:, :, 1] - ty
    et = wrap_to_pi(z[:, :, 2] - anchor[:, :, 2])
    on = problem.track.astype(float)[:, None]
    wf, wft = cfg.formation_weight, cfg.formation_heading_weight
    terms[:, 0] = np.sum(on * (wf * (ex**2 + ey**2) + wft * et**2)[:, 1:], axis=1)
    gx, gy, gt = np.zeros((N, H + 1)), np.zeros((N, H + 1)), np.zeros((N, H + 1))
    gx[:, 1:], gy[:, 1:], gt[:, 1:] = (
        on * 2 * wf * ex[:, 1:],
        on * 2 * wf * ey[:, 1:],
        on * 2 * wft * et[:, 1:],
    )
    qx, qy, qt = cfg.terminal_weight
    terms[:, 4] = qx * ex[:, H] ** 2 + qy * ey[:, H] ** 2 + qt * et[:, H] ** 2
    gx[:, H] += 2 * qx * ex[:, H]
    gy[:, H] += 2 * qy * ey[:, H]
    gt[:, H] += 2 * qt * et[:, H]
    lam[..., 0] += gx
    lam[..., 1] += gy
    lam[..., 2] += gt
    follow = np.flatnonzero(problem.parent >= 0)
    if len(follow):
        # d/dz_anchor of e = (p - a - R(theta_a) o, theta - theta_a): -I on the position,
        # and theta_a turns the offset: dT/dtheta_a = (-(T_y - a_y), T_x - a_x).
        rx, ry = tx - anchor[..., 0], ty - anchor[..., 1]
        cross = np.stack((-gx, -gy, gx * ry - gy * rx - gt), axis=-1)
        np.add.at(lam, problem.parent[follow], cross[follow])

    if len(problem.consensus):
        ci, cj = problem.consensus[:, 0], problem.consensus[:, 1]
        dist, unit = _units(z[ci, 1:, :2] - z[cj, 1:, :2])
        e = dist - problem.consensus_distance[:, None]
        eth = wrap_to_pi(z[ci, 1:, 2] - z[cj, 1:, 2])
        wd, wdt = cfg.consensus_distance_weight, cfg.consensus_heading_weight
        np.add.at(terms[:, 1], ci, np.sum(wd * e**2 + wdt * eth**2, axis=1))
        g = np.concatenate((2 * wd * e[..., None] * unit, 2 * wdt * eth[..., None]), axis=-1)
        np.add.at(lam[:, 1:], ci, g)
        np.add.at(lam[:, 1:], cj, -g)

    dist, unit = _units(z[:, 1:, None, :2] - problem.obstacles[:, None, :, :])  # (N, H, M)
    value, slope = barrier(dist, cfg, smooth)
    terms[:, 2] = value.sum(axis=(1, 2))
    lam[:, 1:, :2] += np.sum(slope[..., None] * unit, axis=2)

    if len(problem.separation):
        si, sj = problem.separation[:, 0], problem.separation[:, 1]
        dist, unit = _units(z[si, 1:, :2] - z[sj, 1:, :2])
        value, slope = separation_barrier(dist, cfg)
        np.add.at(terms[:, 5], si, value.sum(axis=1))
        g = slope[..., None] * unit
        np.add.at(lam[:, 1:, :2], si, g)
        np.add.at(lam[:, 1:, :2], sj, -g)
    if len(problem.fixed_owner):
        fo = problem.fixed_owner
        dist, unit = _units(z[fo, 1:, :2] - problem.fixed_states[:, 1:, :2])
        value, slope = separation_barrier(dist - problem.fixed_radius[:, None], cfg)
        np.add.at(terms[:, 5], fo, value.sum(axis=1))
        np.add.at(lam[:, 1:, :2], fo, slope[..., None] * unit)

    weights = _weights(cfg)
    terms[:, 3] = np.sum(weights * V**2, axis=(1, 2))
    total = float(terms.sum())
    if not want_grad:
        return total, None, terms
    grad = 2 * weights * V
    mu = lam[:, H].copy()
    for h in range(H - 1, -1, -1):
        c, s = np.cos(z[:, h, 2]), np.sin(z[:, h, 2])
        vx, vy = V[:, h, 0], V[:, h, 1]
        grad[:, h, 0] += dt * (c * mu[:, 0] + s * mu[:, 1])
        grad[:, h, 1] += dt * (-s * mu[:, 0] + c * mu[:, 1])
        grad[:, h, 2] += dt * mu[:, 2]
        if h >= 1:
            mu[:, 2] += dt * (mu[:, 0] * (-s * vx - c * vy) + mu[:, 1] * (c * vx - s * vy))
            mu += lam[:, h]
    return total, grad.ravel(), terms


def _sensitivities(z: np.ndarray, V: np.ndarray, dt: float) -> np.ndarray:
    """``(N, H+1, 3, 3 H)`` ``dz[i, h] / dV[i]`` of every robot's rollout."""
    N, H = V.shape[0], V.shape[1]
    S = np.zeros((N, H + 1, 3, 3 * H))
    for h in range(H):
        c, s = np.cos(z[:, h, 2]), np.sin(z[:, h, 2])
        vx, vy = V[:, h, 0], V[:, h, 1]
        S[:, h + 1] = S[:, h]
        S[:, h + 1, 0] += (dt * (-s * vx - c * vy))[:, None] * S[:, h, 2]
        S[:, h + 1, 1] += (dt * (c * vx - s * vy))[:, None] * S[:, h, 2]
        S[:, h + 1, 0, 3 * h], S[:, h + 1, 0, 3 * h + 1] = dt * c, -dt * s
        S[:, h + 1, 1, 3 * h], S[:, h + 1, 1, 3 * h + 1] = dt * s, dt * c
        S[:, h + 1, 2, 3 * h + 2] = dt
    return S


def _radial_curvature(dist, unit, curv):
    """``curv n n'`` as ``(..., 3, 3)`` state blocks (zero without a direction)."""
    block = np.zeros((*dist.shape, 3, 3))
    c = np.where(dist > _TINY, curv, 0.0)
    block[..., :2, :2] = c[..., None, None] * unit[..., :, None] * unit[..., None, :]
    return block


def _pair_blocks(C, i, j, h, block):
    """Adds a term in ``z_i - z_j``'s curvature ``block`` to the four blocks it spans."""
    np.add.at(C, (h, i, i), block)
    np.add.at(C, (h, j, j), block)
    np.add.at(C, (h, i, j), -block)
    np.add.at(C, (h, j, i), -block)


def joint_gauss_newton(V: np.ndarray, problem: JointProblem) -> np.ndarray:
    """The ``(3 H N, 3 H N)`` Gauss-Newton model of the joint merit (``smooth=True``).

    As :func:`controllers.cost.cost_and_grad`'s model per robot — ``J'W J`` of the
    least-squares terms, the barriers' radial curvature ``phi'' n n'`` — with the pairwise
    terms' cross blocks between the two robots they couple (a formation residual depends on
    the anchor's pose, turned by its heading), so the model is positive definite and exact
    where the local model is.
    """
    cfg = problem.config
    N, H, dt = problem.num_robots, cfg.horizon, cfg.dt
    V = np.asarray(V, dtype=np.float64).reshape(N, H, 3)
    z = joint_rollout(problem.z0, V, dt)
    anchor, tx, ty = _anchors(problem, z)
    C = np.zeros((H + 1, N, N, 3, 3))
    stages = np.arange(1, H + 1)

    # Formation and terminal: residual r = (p - T, theta - theta_a), weights W (2w).
    wf, wft = cfg.formation_weight, cfg.formation_heading_weight
    qx, qy, qt = cfg.terminal_weight
    W = np.zeros((N, H + 1, 3))
    on = problem.track.astype(float)[:, None]
    W[:, 1:] = on[..., None] * np.array([2 * wf, 2 * wf, 2 * wft])
    W[:, H] += np.array([2 * qx, 2 * qy, 2 * qt])
    own = np.arange(N)
    for h in stages:
        C[h, own, own] += W[:, h, :, None] * np.eye(3)
    follow = np.flatnonzero(problem.parent >= 0)
    if len(follow):
        Jp = np.zeros((N, H + 1, 3, 3))  # dr / dz_anchor
        Jp[..., 0, 0] = Jp[..., 1, 1] = Jp[..., 2, 2] = -1.0
        Jp[..., 0, 2] = ty - anchor[..., 1]
        Jp[..., 1, 2] = -(tx - anchor[..., 0])
        for h in stages:
            Wd = W[follow, h, :, None] * np.eye(3)  # (F, 3, 3)
            J = Jp[follow, h]
            p = problem.parent[follow]
            hh = np.full(len(follow), h)
            np.add.at(C, (hh, follow, p), Wd @ J)
            np.add.at(C, (hh, p, follow), np.swapaxes(J, 1, 2) @ Wd)
            np.add.at(C, (hh, p, p), np.swapaxes(J, 1, 2) @ Wd @ J)

    if len(problem.consensus):
        ci, cj = problem.consensus[:, 0], problem.consensus[:, 1]
        dist, unit = _units(z[ci, 1:, :2] - z[cj, 1:, :2])  # (P, H)
        block = _radial_curvature(
            dist, unit, np.full(dist.shape, 2 * cfg.consensus_distance_weight)
        )
        block[..., 2, 2] = 2 * cfg.consensus_heading_weight
        P = len(ci)
        _pair_blocks(
            C,
            np.repeat(ci, H),
            np.repeat(cj, H),
            np.tile(stages, P),
            block.reshape(P * H, 3, 3),
        )

    dist, unit = _units(z[:, 1:, None, :2] - problem.obstacles[:, None, :, :])  # (N, H, M)
    width = cfg.safety_radius - cfg.obstacle_radius
    rho = (dist - cfg.obstacle_radius) / width
    rho0, clip, mu = cfg.barrier_smoothing_rho, cfg.rho_clip, cfg.barrier_weight
    curv = np.where(
        rho < rho0,
        mu / (rho0 * width) ** 2,
        np.where(rho > 1.0 - clip, 0.0, mu / (np.maximum(rho, rho0) * width) ** 2),
    )
    curv = np.where(dist >= cfg.safety_radius, 0.0, curv)
    blocks = _radial_curvature(dist, unit, curv).sum(axis=2)  # (N, H, 3, 3)
    C[1:, own, own] += np.swapaxes(blocks, 0, 1)

    def separation_curvature(gap):
        width = cfg.separation_safety_radius - cfg.separation_radius
        rho = (gap - cfg.separation_radius) / width
        value = cfg.separation_weight / (np.maximum(rho, SEPARATION_RHO0) * width) ** 2
        return np.where(gap >= cfg.separation_safety_radius, 0.0, value)

    if len(problem.separation):
        si, sj = problem.separation[:, 0], problem.separation[:, 1]
        dist, unit = _units(z[si, 1:, :2] - z[sj, 1:, :2])
        block = _radial_curvature(dist, unit, separation_curvature(dist))
        Q = len(si)
        _pair_blocks(
            C, np.repeat(si, H), np.repeat(sj, H), np.tile(stages, Q), block.reshape(Q * H, 3, 3)
        )
    if len(problem.fixed_owner):
        fo = problem.fixed_owner
        dist, unit = _units(z[fo, 1:, :2] - problem.fixed_states[:, 1:, :2])
        block = _radial_curvature(
            dist, unit, separation_curvature(dist - problem.fixed_radius[:, None])
        )
        R = len(fo)
        np.add.at(
            C, (np.tile(stages, R), np.repeat(fo, H), np.repeat(fo, H)), block.reshape(R * H, 3, 3)
        )

    S = _sensitivities(z, V, dt)  # (N, H+1, 3, 3H)
    tmp = np.einsum("hijab,jhbk->hijak", C[1:], S[:, 1:], optimize=True)
    model = np.einsum("ihal,hijak->iljk", S[:, 1:], tmp, optimize=True).reshape(
        3 * H * N, 3 * H * N
    )
    model = 0.5 * (model + model.T)
    model[np.diag_indices_from(model)] += np.tile(2.0 * _weights(cfg), H * N) + 1e-9
    return model
