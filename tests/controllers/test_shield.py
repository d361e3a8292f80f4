"""The DMPC as safety shield: its cost against the numpy reference and finite differences,
its solve (pass-through where no barrier reaches, a KKT point of the box problem where one
does), and the shielded policy in closed loop (bounds, collisions removed, minimal
invasiveness, failures, channel, bad inner actions)."""

from __future__ import annotations

import numpy as np
import pytest

import vform_env
from baselines.classic import PotentialFieldPolicy, RandomPolicy
from controllers.config import DMPCConfig
from controllers.problem import LocalProblem
from controllers.shield import ShieldConfig, ShieldedPolicy, ShieldReport, shield_of
from controllers.shield_cost import (
    SHIELD_TERM_NAMES,
    pull_weights,
    shield_config,
    shield_cost_and_grad,
    shield_cost_numpy,
    shield_parameters,
    solve_shield,
)
from vform_eval.rollout import record_episode

CFG = DMPCConfig()
H = CFG.horizon


def banded_problem(rng, config=CFG, cells=12):
    """A problem whose every barrier is active: cells and two others (a robot and a moving
    disc) inside their bands, out of reach of the collision plateau for small commands."""
    z0 = np.array([rng.normal(0, 1), rng.normal(0, 1), rng.normal(0, 0.5)])
    s = config.length_scale
    angle = rng.uniform(0, 2 * np.pi, cells)
    radius = rng.uniform(2.9, 3.7, cells) * s
    obstacles = z0[:2] + np.stack((np.cos(angle), np.sin(angle)), 1) * radius[:, None]
    others = np.zeros((2, H + 1, 3))
    others[0, :, :2] = z0[:2] + np.array([1.2, 0.3]) * s
    others[1, :, :2] = z0[:2] + np.array([-0.4, -1.5]) * s + 0.05 * s * np.arange(H + 1)[:, None]
    return LocalProblem(
        config,
        z0,
        np.zeros((H + 1, 3)),
        obstacles=obstacles,
        others=others,
        others_radius=np.array([0.0, 0.2 * s]),
    )


def kernel(V, problem, command, pull, smooth=True, hessian=False):
    grad, terms = np.empty(3 * H), np.empty(len(SHIELD_TERM_NAMES))
    hess = np.empty((3 * H, 3 * H)) if hessian else np.empty((0, 0))
    total = shield_cost_and_grad(
        np.ascontiguousarray(V, dtype=float).ravel(),
        np.tile(command, H),
        pull,
        problem.z0,
        problem.obstacles,
        problem.others,
        problem.others_radius,
        shield_parameters(problem.config),
        smooth,
        grad,
        terms,
        hess,
    )
    return total, grad, terms, hess


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_the_kernel_matches_the_numpy_reference_and_finite_differences(scale):
    config = DMPCConfig(length_scale=scale)
    rng = np.random.default_rng(int(10 * scale))
    pull = ShieldConfig().pull(config)
    for _ in range(5):
        problem = banded_problem(rng, config)
        command = rng.uniform(-0.3, 0.3, 3) * [scale, scale, 1.0]
        V = rng.uniform(-0.3, 0.3, (H, 3)) * [scale, scale, 1.0]
        ref_total, ref_grad, ref_terms = shield_cost_numpy(V, problem, command, pull)
        total, grad, terms, hess = kernel(V, problem, command, pull, hessian=True)
        assert ref_terms["obstacle"] > 0 and ref_terms["separation"] > 0 and ref_terms["pull"] > 0
        np.testing.assert_allclose(total, ref_total, rtol=1e-12)
        np.testing.assert_allclose(terms, [ref_terms[k] for k in SHIELD_TERM_NAMES], rtol=1e-12)
        np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9)
        x, step = V.ravel(), 1e-6
        fd = np.array(
            [
                (
                    kernel(x + step * e, problem, command, pull)[0]
                    - kernel(x - step * e, problem, command, pull)[0]
                )
                / (2 * step)
                for e in np.eye(3 * H)
            ]
        )
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))
        # The Hessian model: symmetric, positive definite, the pull's curvature at least.
        np.testing.assert_allclose(hess, hess.T)
        assert np.linalg.eigvalsh(hess - 2 * np.diag(pull)).min() > -1e-9


def test_the_shield_cost_is_the_dmpc_cost_without_tracking_plus_the_pull():
    rng = np.random.default_rng(3)
    problem = banded_problem(rng)
    zeroed = shield_config(CFG)
    assert zeroed.formation_weight == zeroed.effort_weight == 0.0
    assert zeroed.terminal_weight == (0.0, 0.0, 0.0)
    assert zeroed.barrier_weight == CFG.barrier_weight
    assert zeroed.separation_weight == CFG.separation_weight
    assert shield_config(DMPCConfig(length_scale=3.0)).safety_radius == 3.0 * CFG.safety_radius
    command = np.array([0.2, -0.1, 0.3])
    pull = pull_weights(H, 4.0, 2.0, 0.5)
    np.testing.assert_allclose(pull[:3], [4.0, 4.0, 2.0])
    np.testing.assert_allclose(pull[3:], np.tile([2.0, 2.0, 1.0], H - 1))
    V = np.tile(command, (H, 1))
    _, _, terms, _ = kernel(V, problem, command, pull)
    assert terms[0] == 0.0  # the policy's command held: no pull


def test_a_command_no_barrier_reaches_passes_unchanged():
    problem = LocalProblem(CFG, np.array([1.0, 2.0, 0.3]), np.zeros((H + 1, 3)))
    command = np.array([0.7, -0.4, 0.5])
    result = solve_shield(problem, command, ShieldConfig().pull(CFG))
    assert result.status == "converged" and result.iterations == 0
    assert np.array_equal(result.x, np.tile(command, (H, 1)))


def test_the_solution_is_a_kkt_point_of_the_box_problem():
    # Cells 2.9-3.2 from the robot: every state a command can reach (0.71 away at most)
    # stays inside their band, clear of its kink at r_safe (where the barrier's slope
    # jumps: no gradient condition holds there) and the barrier keeps it off r_obs.
    config = CFG.replace(max_iterations=200, optimality_tolerance=1e-7, step_tolerance=1e-12)
    lower, upper = config.bounds()
    pull = ShieldConfig().pull(config)
    rng = np.random.default_rng(7)
    for _ in range(8):
        z0 = np.array([*rng.normal(0, 1, 2), rng.uniform(-np.pi, np.pi)])
        angle = rng.uniform(0, 2 * np.pi, 3)
        radius = rng.uniform(2.9, 3.2, 3)
        cells = z0[:2] + np.stack((np.cos(angle), np.sin(angle)), 1) * radius[:, None]
        problem = LocalProblem(config, z0, np.zeros((H + 1, 3)), obstacles=cells)
        # Heading at full speed toward a cell, turning: the filter has work to do.
        gap = cells[0] - z0[:2]
        c, s = np.cos(z0[2]), np.sin(z0[2])
        body = np.array([c * gap[0] + s * gap[1], -s * gap[0] + c * gap[1]])
        command = np.array([*(body / np.abs(body).max()), 0.5])
        result = solve_shield(problem, command, pull, config=config)
        x = result.x.ravel()
        # Converged, or stopped where no descent is left to rounding (the residual says).
        assert result.success and np.all(x >= lower) and np.all(x <= upper)
        _, grad, _ = shield_cost_numpy(x, problem, command, pull)
        projected = x - np.clip(x - grad, lower, upper)
        assert np.abs(projected).max() <= 1e-6
        assert np.abs(x[:3] - command).max() > 1e-2  # it did change the command


def test_bad_shield_settings_are_one_line_errors():
    for field, value in (
        ("weight", 0.0),
        ("turn_weight", float("nan")),
        ("tail", 1.5),
        ("change_tolerance", 0.0),
        ("max_iterations", 0),
        ("max_iterations", 2.5),
    ):
        with pytest.raises(ValueError, match=f"ShieldConfig.{field}"):
            ShieldConfig(**{field: value})


# --------------------------------------------------------------------------- closed loop


class ConstantPolicy:
    """The same command for every agent (zeros: stand still; huge: out of the box)."""

    def __init__(self, command):
        self.command = np.asarray(command, dtype=np.float32)

    def reset(self):
        pass

    def act(self, observations, infos):
        return {agent: self.command.copy() for agent in infos}


def shielded(env, inner, **settings):
    return ShieldedPolicy.from_env(env, inner, shield=ShieldConfig(**settings))


def test_commands_stay_in_the_action_box():
    env = vform_env.parallel_env("corridor", max_steps=60)
    space = env.action_space(env.possible_agents[0])
    for inner in (RandomPolicy(env, 0), ConstantPolicy([50.0, -50.0, 9.0])):
        policy = shielded(env, inner)
        record = record_episode(env, policy, seed=0)
        assert np.all(record.commands >= space.low - 1e-6)
        assert np.all(record.commands <= space.high + 1e-6)
        report = policy.last_report
        assert isinstance(report, ShieldReport)
        assert np.all(np.abs(report.policy_commands) <= space.high + 1e-12)


def test_the_shield_removes_the_random_policys_collisions():
    for scenario in ("paper", "corridor"):
        for seed in (0, 1):
            env = vform_env.parallel_env(scenario, max_steps=400)
            plain = record_episode(env, RandomPolicy(env, seed), seed=seed).collisions.sum()
            policy = shielded(env, RandomPolicy(env, seed))
            record = record_episode(env, policy, seed=seed)
            filtered = record.collisions.sum()
            assert plain >= 5, (scenario, seed, plain)
            assert 10 * filtered <= plain, (scenario, seed, plain, filtered)
            summary = shield_of(policy)
            assert summary["commands"] == record.commands[:, :, 0].size
            assert 0 < summary["changed_commands"] < summary["commands"]
            assert np.all(np.isfinite(record.solve_time)) and summary["mean_solve_s"] > 0


def test_a_safe_policy_passes_unchanged():
    # Standing still or flying the V by potential field on the open map: no cell anywhere
    # and the V's spacing beyond the separation band, so no barrier ever reaches.
    for make in (lambda env: ConstantPolicy([0.0, 0.0, 0.0]), PotentialFieldPolicy):
        env = vform_env.parallel_env("open", max_steps=120)
        plain = record_episode(env, make(env), seed=0)
        policy = shielded(env, make(env))
        record = record_episode(env, policy, seed=0)
        np.testing.assert_array_equal(record.commands, plain.commands)
        summary = shield_of(policy)
        assert summary["changed_commands"] == 0 and summary["max_change"] == 0.0
        assert np.all(record.iterations == 0)


def test_it_re_forms_after_a_failure_and_reads_a_lossy_channel():
    for options in (
        {"failures": ("robot_1@2.0:remove",)},
        {"comm_delay": 2, "comm_loss": 0.3},
    ):
        env = vform_env.parallel_env("paper", max_steps=50, **options)
        policy = shielded(env, RandomPolicy(env, 0))
        record_episode(env, policy, seed=0)
        assert policy.channel == ("comm_delay" in options)
        members = policy.members
        assert len(members) == (4 if "failures" in options else 5)
        # Each robot of the team still filters its own command.
        assert [s.robot for s in policy.team.solvers] == members
        assert policy.last_report.commands.shape == (len(members), 3)


def test_stats_are_per_episode():
    env = vform_env.parallel_env("paper", max_steps=30)
    policy = shielded(env, RandomPolicy(env, 0))
    assert shield_of(policy) is None
    record_episode(env, policy, seed=0)
    first = shield_of(policy)
    assert first["commands"] == 150 and 0 <= first["changed_fraction"] <= 1
    policy.reset()
    assert shield_of(policy) is None and policy.stats.commands == 0


class BrokenPolicy(ConstantPolicy):
    def __init__(self, broken):
        super().__init__([0.0, 0.0, 0.0])
        self.broken = broken

    def act(self, observations, infos):
        actions = super().act(observations, infos)
        if isinstance(self.broken, str):
            del actions["robot_1"]
        else:
            actions["robot_1"] = self.broken
        return actions


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        ("missing", "gave no action for 'robot_1'"),
        (np.array([np.nan, 0.0, 0.0]), "'robot_1' is not finite"),
        (np.zeros(2), "'robot_1' is not 3 numbers"),
    ],
)
def test_a_bad_inner_action_is_a_one_line_error(broken, message):
    env = vform_env.parallel_env("open", max_steps=5)
    policy = shielded(env, BrokenPolicy(broken))
    observations, infos = env.reset(seed=0)
    policy.reset()
    with pytest.raises(ValueError, match=message):
        policy.act(observations, infos)
