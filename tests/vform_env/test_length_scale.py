"""One length scale (issue 15, item 1): ``length_scale = S`` multiplies every length and speed
default of the env and the DMPC together, explicit values winning, so that the paper's setup
fits robots S times the paper's size."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import vform_env
from controllers.config import DMPCConfig
from controllers.cost import cost_and_grad_numpy
from controllers.policy import DMPCPolicy
from controllers.problem import LocalProblem
from vform_env import scenarios
from vform_env.config import SCALED_LENGTHS, SCALED_SPEEDS, EnvConfig
from vform_env.gridmap import GridMap


@pytest.mark.parametrize("scale", [0.05, 0.3, 4.0])
def test_env_lengths_and_speeds_scale_and_explicit_values_win(scale):
    paper, scaled = EnvConfig(), EnvConfig(length_scale=scale, robot_radius=0.2)
    for name in (*SCALED_LENGTHS, *SCALED_SPEEDS):
        if name != "robot_radius":
            assert getattr(scaled, name) == pytest.approx(getattr(paper, name) * scale), name
    assert scaled.robot_radius == 0.2  # explicit wins
    for name in (
        "dt",
        "w_max",
        "sigma_theta_deg",
        "physics_substeps",
        "max_obstacles",
        "formation",
    ):
        assert getattr(scaled, name) == getattr(paper, name), name
    # Scaling a scaled config again changes nothing (replace re-runs the checks).
    again = dataclasses.replace(scaled, noise=False)
    assert again.v_max == scaled.v_max and again.sensing_radius == scaled.sensing_radius


def test_bad_scales_are_refused_at_construction():
    for bad in (0, -1, float("nan"), 1e9, "2"):
        with pytest.raises(ValueError, match="length_scale"):
            EnvConfig(length_scale=bad)
        with pytest.raises(ValueError, match="length_scale"):
            DMPCConfig(length_scale=bad)


def test_dmpc_scales_lengths_speeds_and_squared_length_weights():
    paper, scale = DMPCConfig(), 0.25
    scaled = DMPCConfig.scaled(scale, barrier_weight=3.0)
    assert scaled.barrier_weight == 3.0  # explicit; dimensionless anyway
    assert scaled.obstacle_radius == pytest.approx(paper.obstacle_radius * scale)
    assert scaled.v_max == pytest.approx(paper.v_max * scale)
    assert scaled.formation_weight == pytest.approx(paper.formation_weight / scale**2)
    assert scaled.terminal_weight[:2] == pytest.approx(
        np.array(paper.terminal_weight[:2]) / scale**2
    )
    assert scaled.terminal_weight[2] == paper.terminal_weight[2]
    assert scaled.formation_heading_weight == paper.formation_heading_weight
    assert scaled.effort_turn_weight == paper.effort_weight  # the turn rate keeps its weight
    assert scaled.w_max == paper.w_max and scaled.horizon == paper.horizon


@pytest.mark.parametrize("scale", [0.1, 3.0])
def test_the_local_problem_is_scale_invariant(scale):
    """The cost of the scaled problem at the scaled commands is the paper's cost."""
    rng = np.random.default_rng(0)
    paper, scaled = DMPCConfig(), DMPCConfig(length_scale=scale)
    H = paper.horizon
    anchor = np.cumsum(rng.normal(0, 0.3, (H + 1, 3)), axis=0)
    neighbours = anchor[None] + [1.5, -1.0, 0.1]
    others = anchor[None] + [[0.9, 0.4, 0.0]]
    obstacles = anchor[0, :2] + rng.normal(0, 3.0, (12, 2))
    z0 = anchor[0] + [0.3, -0.2, 0.05]

    def problem(config, s):
        lengths = np.array([s, s, 1.0])
        return LocalProblem(
            config,
            z0 * lengths,
            anchor * lengths,
            np.array([-1.4, 1.4]) * s,
            True,
            neighbours * lengths,
            np.array([2.0 * s]),
            obstacles * s,
            others * lengths,
            np.array([0.3 * s]),
        )

    V = rng.uniform(-0.8, 0.8, (H, 3))
    base, base_grad, base_terms = cost_and_grad_numpy(V, problem(paper, 1.0))
    value, grad, terms = cost_and_grad_numpy(V * [scale, scale, 1.0], problem(scaled, scale))
    assert value == pytest.approx(base, rel=1e-9)
    for name in terms:
        assert terms[name] == pytest.approx(base_terms[name], rel=1e-9, abs=1e-12), name
    # d/dv scales by 1/S, d/dw not at all.
    expected = base_grad.reshape(H, 3) / [scale, scale, 1.0]
    assert np.allclose(grad.reshape(H, 3), expected, rtol=1e-8, atol=1e-12)


def test_the_env_takes_the_scenarios_scale_and_the_dmpc_the_envs():
    scenario = dataclasses.replace(scenarios.get_scenario("open", 0), length_scale=2.0)
    env = vform_env.parallel_env(scenario)
    assert env.length_scale == 2.0 and env.config.length_scale == 2.0
    assert env.config.robot_radius == pytest.approx(0.6) and env.formation_spec.spacing == 4.0
    policy = DMPCPolicy.from_env(env, warm=False)
    assert policy.team.config.length_scale == 2.0
    assert policy.team.config.v_max == pytest.approx(2.0)
    # The option wins over the scenario's.
    assert vform_env.parallel_env(scenario, length_scale=1.0).config.robot_radius == 0.3
    # A V given explicitly keeps its spacing.
    assert vform_env.parallel_env(scenario, spacing=3.0).formation_spec.spacing == 3.0


def _resampled(name: str, scale: float):
    """``name``'s scenario on its map resampled by ``scale`` (cells ``scale`` times larger),
    its path and speed scaled, made for ``length_scale = scale``."""
    base = scenarios.get_scenario(name, 0)
    grid = base.grid
    return base, dataclasses.replace(
        base,
        grid=GridMap(
            grid.occupancy,
            resolution=grid.resolution * scale,
            origin=tuple(np.asarray(grid.origin) * scale),
        ),
        path=base.path * scale,
        raw_path=None,
        nominal_speed=base.nominal_speed * scale,
        length_scale=scale,
    )


def _dmpc_positions(scenario, steps: int) -> np.ndarray:
    env = vform_env.parallel_env(scenario, noise=False, max_steps=steps)
    policy = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    policy.reset()
    positions = [env.true_poses[:, :2]]
    while env.agents:
        observations, _, _, _, infos = env.step(policy.act(observations, infos))
        positions.append(env.true_poses[:, :2])
    return np.array(positions)


@pytest.mark.parametrize("scale", [0.5, 3.0])
def test_the_paper_run_on_a_map_resampled_by_s_is_the_paper_run_scaled_by_s(scale):
    """Noise off, 30 s of the paper scenario (past the first extra obstacle): the same
    trajectories to 1 % of a robot radius. Not to rounding: the SQP's stopping tests
    compare a gradient and a step whose entries mix map units and radians, so at another
    scale it stops at iterates a little apart, and the closed loop near obstacles carries
    that on (over a whole episode on ``open`` the paths stay within 5 % of a radius)."""
    base, scaled = _resampled("paper", scale)
    a, b = _dmpc_positions(base, 300), _dmpc_positions(scaled, 300)
    assert a.shape == b.shape
    assert np.abs(b / scale - a).max() < 0.01 * 0.3


@pytest.mark.slow
def test_a_whole_open_episode_scales():
    base, scaled = _resampled("open", 0.5)
    a, b = _dmpc_positions(base, 3000), _dmpc_positions(scaled, 3000)
    assert a.shape == b.shape  # both end at the goal on the same step
    assert len(a) < 3001
    assert np.abs(b / 0.5 - a).max() < 0.05 * 0.3
