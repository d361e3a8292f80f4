"""The local cost: numpy reference vs compiled kernel, gradients, barrier, problem data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import DMPCConfig
from controllers.cost import (
    SEPARATION_RHO0,
    TERM_NAMES,
    barrier,
    cost_and_grad,
    cost_and_grad_numpy,
    cost_numpy,
    rollout,
    separation_barrier,
)
from controllers.local import solve_local
from controllers.problem import LocalProblem, select_obstacles
from vform_model.geometry import euler_rollout

CFG = DMPCConfig()
H = CFG.horizon
NO_HESS = np.empty((0, 0))


def random_problem(rng, K=2, M=20, track=True, band_only=False, config=CFG, R=2):
    """A problem around a random pose; obstacles sit in the barrier band of ``z0`` (with
    ``band_only`` far enough inside it that small commands never leave it), and ``R`` other
    robots drift through the separation band."""
    z0 = np.r_[rng.normal(0.0, 2.0, 2), rng.uniform(-4.0, 4.0)]
    anchor = np.cumsum(rng.normal(0.0, 0.1, (H + 1, 3)), axis=0) + z0 + [0.5, 0.3, 0.2]
    neighbours = anchor[None] + rng.normal(0.0, 1.0, (K, 1, 3))
    low, high = (2.85, 3.65) if band_only else (2.0, 4.5)
    angle = rng.uniform(0.0, 2.0 * np.pi, M)
    radius = rng.uniform(low, high, M)
    obstacles = z0[:2] + np.stack((np.cos(angle), np.sin(angle)), 1) * radius[:, None]
    bearing = rng.uniform(0.0, 2.0 * np.pi, R)
    start = z0[:2] + np.stack((np.cos(bearing), np.sin(bearing)), 1) * rng.uniform(0.5, 1.7, (R, 1))
    drift = rng.normal(0.0, 0.05, (R, 1, 2)) * np.arange(H + 1)[None, :, None]
    others = np.concatenate((start[:, None, :] + drift, np.zeros((R, H + 1, 1))), axis=2)
    return LocalProblem(
        config,
        z0,
        anchor,
        rng.normal(0.0, 1.5, 2),
        track,
        neighbours,
        rng.uniform(0.5, 3.0, K),
        obstacles,
        others,
    )


def compiled(V, problem, smooth=False, hess=NO_HESS):
    grad, terms = np.empty(3 * H), np.empty(len(TERM_NAMES))
    f = cost_and_grad(
        np.ascontiguousarray(V, dtype=float).ravel(), *problem.arrays(), smooth, grad, terms, hess
    )
    return f, grad, terms


CASES = [  # (K, M, track)
    (2, 20, True),
    (0, 20, True),
    (2, 0, True),
    (0, 0, True),
    (3, 60, False),
    (1, 5, False),
]


@pytest.mark.parametrize(("K", "M", "track"), CASES)
@pytest.mark.parametrize("smooth", [False, True])
def test_compiled_matches_numpy_reference(K, M, track, smooth):
    rng = np.random.default_rng(100 * K + M + track)
    for i in range(10):
        problem = random_problem(rng, K, M, track, band_only=i % 2 == 0)
        V = rng.uniform(-1.0, 1.0, (H, 3))
        f_ref, g_ref, terms_ref = cost_and_grad_numpy(V, problem, smooth)
        f, g, terms = compiled(V, problem, smooth)
        np.testing.assert_allclose(f, f_ref, rtol=1e-9)
        np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9 * np.abs(g_ref).max())
        np.testing.assert_allclose(terms, [terms_ref[k] for k in TERM_NAMES], rtol=1e-9, atol=1e-12)
        assert cost_numpy(V, problem, smooth)[0] == pytest.approx(f_ref, rel=1e-12)


def test_compiled_kernel_reads_every_parameter_from_the_right_slot():
    # Table 1 repeats values (50, 30): distinct ones catch a swapped index.
    cfg = DMPCConfig(
        dt=0.13,
        formation_weight=41.0,
        formation_heading_weight=27.0,
        consensus_distance_weight=53.0,
        consensus_heading_weight=31.0,
        effort_weight=0.7,
        terminal_weight=(11.0, 17.0, 3.0),
        obstacle_radius=2.2,
        safety_radius=3.9,
        barrier_weight=6.0,
        collision_cost=3e5,
        rho_clip=1e-7,
        barrier_smoothing_rho=2e-3,
        separation_weight=5.0,
        separation_radius=0.7,
        separation_safety_radius=1.9,
    )
    rng = np.random.default_rng(12)
    for i in range(10):
        problem = random_problem(rng, K=2, M=20, band_only=i % 2 == 0, config=cfg)
        V = rng.uniform(-1.0, 1.0, 3 * H)
        for smooth in (False, True):
            f_ref, g_ref, _ = cost_and_grad_numpy(V, problem, smooth)
            f, g, _ = compiled(V, problem, smooth)
            np.testing.assert_allclose(f, f_ref, rtol=1e-9)
            np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9 * np.abs(g_ref).max())


def test_some_cases_really_hit_the_band_and_the_plateau():
    rng = np.random.default_rng(3)
    values = [
        compiled(rng.uniform(-1, 1, 3 * H), random_problem(rng, M=M, band_only=M > 3))[2][2]
        for M in (3, 20)
        for _ in range(20)
    ]
    assert any(0 < v < CFG.collision_cost for v in values)
    assert any(v >= CFG.collision_cost for v in values)


@pytest.mark.parametrize(("K", "M", "track"), CASES)
@pytest.mark.parametrize("smooth", [False, True])
def test_gradient_matches_central_differences(K, M, track, smooth):
    rng = np.random.default_rng(7 + K + M)
    for _ in range(5):
        problem = random_problem(rng, K, M, track, band_only=True)
        V = rng.uniform(-0.3, 0.3, 3 * H)  # moves <= 0.21: obstacles stay inside the band
        _, g, _ = compiled(V, problem, smooth)
        eps = 1e-6
        fd = np.array(
            [
                (
                    compiled(V + eps * e, problem, smooth)[0]
                    - compiled(V - eps * e, problem, smooth)[0]
                )
                / (2 * eps)
                for e in np.eye(3 * H)
            ]
        )
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_band_obstacles_contribute_with_nonzero_gradient():
    rng = np.random.default_rng(11)
    problem = random_problem(rng, K=0, M=10, band_only=True)
    V = np.zeros(3 * H)
    _, _, terms = compiled(V, problem)
    assert 0 < terms[2] < CFG.collision_cost


def test_gauss_newton_hessian_is_exact_at_zero_residual():
    # With every least-squares residual zero the rollout's curvature drops out, so the
    # Gauss-Newton model equals the true Hessian (checked by differencing the gradient).
    rng = np.random.default_rng(5)
    V_star = rng.uniform(-0.8, 0.8, (H, 3))
    z0 = np.array([1.0, -2.0, 0.7])
    problem = LocalProblem(CFG, z0, rollout(z0, V_star, CFG.dt))
    hess = np.empty((3 * H, 3 * H))
    compiled(V_star, problem, hess=hess)
    eps = 1e-6
    fd = np.array(
        [
            (
                compiled(V_star.ravel() + eps * e, problem)[1]
                - compiled(V_star.ravel() - eps * e, problem)[1]
            )
            / (2 * eps)
            for e in np.eye(3 * H)
        ]
    )
    np.testing.assert_allclose(hess, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_gauss_newton_hessian_is_symmetric_positive_definite():
    rng = np.random.default_rng(6)
    for _ in range(10):
        problem = random_problem(rng, K=2, M=30)
        hess = np.empty((3 * H, 3 * H))
        f, g, _ = compiled(rng.uniform(-1, 1, 3 * H), problem, smooth=True, hess=hess)
        np.testing.assert_allclose(hess, hess.T, rtol=0, atol=0)
        assert np.linalg.eigvalsh(hess).min() > 0
        assert np.isfinite(f) and np.all(np.isfinite(g))


def test_track_false_drops_only_the_formation_term():
    rng = np.random.default_rng(8)
    on = random_problem(rng, K=1, M=5)
    off = LocalProblem(
        CFG, on.z0, on.anchor, on.offset, False, on.neighbours, on.neighbour_distance, on.obstacles
    )
    V = rng.uniform(-1, 1, 3 * H)
    _, _, t_on = cost_and_grad_numpy(V, on)
    _, _, t_off = cost_and_grad_numpy(V, off)
    assert t_on["formation"] > 0 and t_off["formation"] == 0
    assert t_off["terminal"] == t_on["terminal"] > 0
    for name in ("consensus", "obstacle", "effort"):
        assert t_off[name] == t_on[name]


def test_terms_of_a_hand_checked_problem():
    # Leader at the origin, reference 1 m ahead and constant; zero commands.
    anchor = np.tile([1.0, 0.0, 0.0], (H + 1, 1))
    problem = LocalProblem(CFG, np.zeros(3), anchor)
    total, terms = cost_numpy(np.zeros((H, 3)), problem)
    assert terms["formation"] == pytest.approx(H * 50.0)
    assert terms["terminal"] == pytest.approx(20.0)
    assert terms["effort"] == terms["consensus"] == terms["obstacle"] == 0.0
    assert total == pytest.approx(H * 50.0 + 20.0)


def test_heading_errors_are_wrapped_but_the_rollout_is_not():
    anchor = np.zeros((H + 1, 3))
    anchor[:, 2] = 2 * math.pi - 0.1  # same heading as -0.1
    problem = LocalProblem(CFG, np.array([0.0, 0.0, -0.1]), anchor)
    _, terms = cost_numpy(np.zeros((H, 3)), problem)
    assert terms["formation"] == pytest.approx(0.0, abs=1e-18)
    V = np.tile([0.0, 0.0, 1.0], (H, 1))
    z = rollout(np.array([0.0, 0.0, 3.1]), V, CFG.dt)
    assert z[-1, 2] == pytest.approx(3.1 + H * CFG.dt)  # beyond pi, unwrapped
    np.testing.assert_allclose(z, euler_rollout(np.array([0.0, 0.0, 3.1]), V, CFG.dt))


# ----------------------------------------------------------------------------- barrier


def test_barrier_values_at_the_boundaries():
    r_obs, r_safe, mu = CFG.obstacle_radius, CFG.safety_radius, CFG.barrier_weight
    d = np.array([r_safe, r_safe + 1.0, 10.0, r_obs, r_obs - 0.5, 0.0])
    value, slope = barrier(d, CFG)
    np.testing.assert_array_equal(value[:3], 0.0)
    np.testing.assert_array_equal(value[3:], CFG.collision_cost)
    np.testing.assert_array_equal(slope, 0.0)
    inside = np.linspace(r_obs + 0.01, r_safe - 0.01, 17)
    rho = (inside - r_obs) / (r_safe - r_obs)
    value, slope = barrier(inside, CFG)
    np.testing.assert_allclose(value, -mu * np.log(rho), rtol=1e-14)
    np.testing.assert_allclose(slope, -mu / (rho * (r_safe - r_obs)), rtol=1e-14)
    assert np.all(np.diff(value) < 0)


def test_barrier_clips_rho_just_outside_r_obs():
    d = CFG.obstacle_radius + 1e-12
    value, slope = barrier(np.array([d]), CFG)
    assert value[0] == pytest.approx(-CFG.barrier_weight * math.log(CFG.rho_clip))
    assert slope[0] == 0.0


def test_smooth_barrier_equals_paper_above_rho0_and_keeps_growing_inside():
    r_obs, width = CFG.obstacle_radius, CFG.safety_radius - CFG.obstacle_radius
    rho0 = CFG.barrier_smoothing_rho
    d = r_obs + width * np.linspace(rho0, 1.2, 200)
    np.testing.assert_array_equal(barrier(d, CFG, smooth=True)[0], barrier(d, CFG)[0])
    # continuity of value and slope at rho0 (C1; the quadratic matches curvature too)
    d0 = r_obs + width * rho0
    eps = 1e-10
    below, above = barrier(np.array([d0 - eps]), CFG, True), barrier(np.array([d0 + eps]), CFG)
    assert below[0][0] == pytest.approx(above[0][0], rel=1e-6)
    assert below[1][0] == pytest.approx(above[1][0], rel=1e-5)
    # monotone growth through r_obs, gradient always pointing outward
    d_in = np.linspace(0.0, d0, 50)
    value, slope = barrier(d_in, CFG, smooth=True)
    assert np.all(np.diff(value[d_in > r_obs]) < 0) and np.all(np.diff(value[d_in <= r_obs]) < 0)
    assert np.all(slope < 0)
    # the plateau's height is kept on top, so a line search still sees it
    assert np.all(value[d_in <= r_obs] > CFG.collision_cost)


def test_compiled_barrier_matches_the_numpy_barrier():
    # One obstacle ahead of a robot moving straight: the obstacle term is the sum of the
    # barrier over the predicted distances, in both variants.
    cfg = CFG.replace(formation_weight=0.0, formation_heading_weight=0.0)
    for distance in (2.0, 2.6, 3.0, 3.9, 4.2):
        problem = LocalProblem(
            cfg,
            np.zeros(3),
            np.zeros((H + 1, 3)),
            track=False,
            obstacles=np.array([[distance + 0.25, 0.0]]),
        )
        V = np.tile([0.5, 0.0, 0.0], H)
        gaps = distance + 0.25 - 0.05 * np.arange(1, H + 1)
        for smooth in (False, True):
            expected = barrier(gaps, cfg, smooth)[0].sum()
            assert compiled(V, problem, smooth)[2][2] == pytest.approx(expected, rel=1e-12)


# ----------------------------------------------------------------------------- problem data


def test_local_problem_defaults_and_validation():
    anchor = np.zeros((H + 1, 3))
    problem = LocalProblem(CFG, [0, 0, 0], anchor)
    assert problem.neighbours.shape == (0, H + 1, 3)
    assert problem.obstacles.shape == (0, 2)
    np.testing.assert_array_equal(problem.target, anchor)
    with pytest.raises(ValueError, match="anchor"):
        LocalProblem(CFG, np.zeros(3), np.zeros((H, 3)))
    with pytest.raises(ValueError, match="z0"):
        LocalProblem(CFG, [0.0, np.nan, 0.0], anchor)
    with pytest.raises(ValueError, match="neighbour_distance"):
        LocalProblem(
            CFG,
            np.zeros(3),
            anchor,
            neighbours=np.zeros((2, H + 1, 3)),
            neighbour_distance=np.ones(1),
        )
    with pytest.raises(ValueError, match="max_obstacles"):
        LocalProblem(CFG, np.zeros(3), anchor, obstacles=np.ones((61, 2)))


def test_target_is_the_offset_slot_in_the_anchor_frame():
    anchor = np.tile([1.0, 2.0, math.pi / 2], (H + 1, 1))
    problem = LocalProblem(CFG, np.zeros(3), anchor, offset=[-1.0, 0.5])
    np.testing.assert_allclose(problem.target[0], [1.0 - 0.5, 2.0 - 1.0, math.pi / 2])


def test_select_obstacles_filters_by_radius_and_count():
    rng = np.random.default_rng(0)
    cells = rng.uniform(-10, 10, (500, 2))
    position = np.array([1.0, -1.0])
    chosen = select_obstacles(cells, position, CFG)
    dist = np.linalg.norm(chosen - position, axis=1)
    assert len(chosen) == CFG.max_obstacles
    assert np.all(dist <= CFG.obstacle_filter_radius) and np.all(np.diff(dist) >= 0)
    all_dist = np.linalg.norm(cells - position, axis=1)
    assert dist.max() <= np.sort(all_dist)[CFG.max_obstacles - 1]
    assert select_obstacles(np.zeros((0, 2)), position, CFG).shape == (0, 2)


def test_separation_barrier_shape():
    cfg = CFG
    d = np.array([0.2, cfg.separation_radius, 1.0, 1.4, cfg.separation_safety_radius, 3.0])
    value, slope = separation_barrier(d, cfg)
    assert value[-1] == value[-2] == 0.0 and slope[-1] == 0.0
    assert np.all(np.diff(value) <= 0) and np.all(value[:4] > 0) and np.all(slope[:4] < 0)
    assert np.all(np.isfinite(value))
    # Continuous where the quadratic continuation takes over.
    width = cfg.separation_safety_radius - cfg.separation_radius
    at = cfg.separation_radius + SEPARATION_RHO0 * width
    below, _ = separation_barrier(np.array([at - 1e-9]), cfg)
    above, _ = separation_barrier(np.array([at + 1e-9]), cfg)
    assert below[0] == pytest.approx(above[0], rel=1e-6)
    off, _ = separation_barrier(d, cfg.replace(separation_weight=0.0))
    assert not off.any()


def test_separation_keeps_a_robot_off_another_in_its_way():
    # The anchor pulls straight through a robot standing still 1.2 ahead.
    z0 = np.zeros(3)
    anchor = np.zeros((H + 1, 3))
    anchor[:, 0] = np.linspace(0.0, 3.0, H + 1)
    blocker = np.tile([1.2, 0.0, 0.0], (1, H + 1, 1))
    pushed = solve_local(LocalProblem(CFG, z0, anchor, others=blocker + np.array([0.0, 0.05, 0.0])))
    states = rollout(z0, pushed.x, CFG.dt)
    gap = np.hypot(states[:, 0] - 1.2, states[:, 1] - 0.05)
    assert gap.min() > CFG.separation_radius
    free = solve_local(
        LocalProblem(
            CFG.replace(separation_weight=0.0),
            z0,
            anchor,
            others=blocker + np.array([0.0, 0.05, 0.0]),
        )
    )
    assert np.hypot(*(rollout(z0, free.x, CFG.dt)[-1, :2] - [1.2, 0.05])) < gap.min()
