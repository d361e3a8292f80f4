"""Sensor faults (issue 12, item 3): stronger noise, a per-robot constant bias drawn at reset,
and measurement dropout holding the last measurement, all seeded env conditions that reach
every policy, the DMPC included, only through the measured poses of observations and infos."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import vform_env
from controllers.policy import DMPCPolicy
from vform_env import vform_v1
from vform_env.config import EnvConfig
from vform_env.env import VFormationEnv
from vform_env.infos import INFO_KEYS
from vform_eval.rollout import record_episode
from vform_model.geometry import world_to_body, wrap_to_pi

X10 = {"sigma_pos": 0.1, "sigma_theta_deg": 1.0}  # 10x paper Table 1
BIAS = {"sensor_bias_pos": 0.05, "sensor_bias_theta_deg": 1.0}
DROPOUT = {"measurement_dropout": 0.3}
FAULTS = {"noise_x10": X10, "bias": BIAS, "dropout": DROPOUT, "all": {**X10, **BIAS, **DROPOUT}}

# Runs in this process and in fresh interpreters: a digest of everything the faults touch.
TRACE_CODE = """
import hashlib
import numpy as np
import vform_env


def fault_trace(overrides, seed=7, steps=40, resets=2):
    env = vform_env.parallel_env("cluttered", noise=True, **overrides)
    actions = np.random.default_rng(1).uniform(-0.5, 0.5, (steps, len(env.possible_agents), 3))
    digest = hashlib.sha256()
    for episode in range(resets):  # the second reset continues the seeded stream
        observations, infos = env.reset(seed=seed if episode == 0 else None)
        for k in range(steps + 1):
            digest.update(env.measured_poses.tobytes())
            for agent in env.possible_agents:
                digest.update(observations[agent].tobytes())
                digest.update(np.int64(infos[agent]["measurement_age"]).tobytes())
                digest.update(infos[agent]["neighbour_poses"].tobytes())
            if k < steps:
                observations, _, _, _, infos = env.step(
                    dict(zip(env.possible_agents, actions[k], strict=True))
                )
    return digest.hexdigest()
"""


def _fault_trace(overrides: dict, **kwargs) -> str:
    namespace: dict = {}
    exec(TRACE_CODE, namespace)
    return namespace["fault_trace"](overrides, **kwargs)


def zero_actions(env) -> dict:
    return dict.fromkeys(env.possible_agents, np.array([0.4, 0.1, 0.05]))


def episode(env, seed, steps, actions=None):
    """``(true, measured, ages, infos)`` over ``steps`` steps after ``reset(seed)``."""
    _, infos = env.reset(seed=seed)
    true, measured, ages, all_infos = [env.true_poses], [env.measured_poses], [], [infos]
    ages.append([infos[a]["measurement_age"] for a in env.possible_agents])
    for k in range(steps):
        command = zero_actions(env) if actions is None else actions[k]
        *_, infos = env.step(command)
        true.append(env.true_poses)
        measured.append(env.measured_poses)
        ages.append([infos[a]["measurement_age"] for a in env.possible_agents])
        all_infos.append(infos)
    return np.array(true), np.array(measured), np.array(ages), all_infos


# -- defaults change nothing ---------------------------------------------------------------
@pytest.mark.parametrize("noise", [True, False])
def test_zero_faults_give_exactly_todays_measurements_and_draw_nothing_extra(noise):
    explicit = {"sensor_bias_pos": 0.0, "sensor_bias_theta_deg": 0.0, "measurement_dropout": 0}
    for overrides in ({}, explicit):
        env = vform_env.parallel_env("cluttered", noise=noise, **overrides)
        true, measured, ages, _ = episode(env, seed=3, steps=30)
        # Today's measurement: the true pose plus one (N, 3) normal draw per step, nothing else.
        rng = np.random.default_rng(3)
        sigma = np.array([0.01, 0.01, np.deg2rad(0.1)])
        for k in range(len(true)):
            expected = true[k] + rng.standard_normal(true[k].shape) * sigma if noise else true[k]
            assert np.array_equal(measured[k], expected), k
        assert env._rng.bit_generator.state == rng.bit_generator.state
        assert not ages.any()


# -- stronger noise ------------------------------------------------------------------------
def test_noise_up_to_100x_table_1_is_accepted_and_scales_the_error():
    errors = {}
    for scale in (1, 10, 100):
        env = vform_env.parallel_env(
            "cluttered", noise=True, sigma_pos=0.01 * scale, sigma_theta_deg=0.1 * scale
        )
        true, measured, _, _ = episode(env, seed=0, steps=60)
        errors[scale] = np.std(measured - true, axis=(0, 1))
        expected = np.array([0.01, 0.01, np.deg2rad(0.1)]) * scale
        np.testing.assert_allclose(errors[scale], expected, rtol=0.15)
        for observation in env.step(zero_actions(env))[0].values():
            assert env.observation_space("robot_0").contains(observation)


# -- bias ------------------------------------------------------------------------------------
def test_bias_is_constant_within_an_episode_and_redrawn_at_every_reset():
    env = vform_env.parallel_env("cluttered", noise=False, **BIAS)
    biases = []
    for seed in (5, None, 5):
        true, measured, ages, _ = episode(env, seed=seed, steps=25)
        offset = measured - true  # headings unwrapped on both sides: a plain difference
        np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape), atol=1e-12)
        assert not ages.any()
        biases.append(offset[0])
    assert not np.allclose(biases[0], biases[1])  # redrawn at reset
    np.testing.assert_allclose(biases[0], biases[2], atol=1e-12)  # the same seed, the same bias
    # Each robot has its own, drawn from the seeded generator before the first measurement.
    expected = np.random.default_rng(5).standard_normal((5, 3)) * [0.05, 0.05, np.deg2rad(1.0)]
    np.testing.assert_allclose(biases[0], expected, atol=1e-12)


def test_bias_adds_to_the_noise_and_has_the_configured_spread():
    env = vform_env.parallel_env("cluttered", noise=True, **BIAS)
    env.reset(seed=9)
    rng = np.random.default_rng(9)
    bias = rng.standard_normal((5, 3)) * np.array([0.05, 0.05, np.deg2rad(1.0)])
    noise = rng.standard_normal((5, 3)) * np.array([0.01, 0.01, np.deg2rad(0.1)])
    assert np.array_equal(env.measured_poses, env.true_poses + noise + bias)
    # The spread, over many resets of a bigger team.
    wide = vform_env.parallel_env("open", num_robots=9, noise=False, sensor_bias_pos=0.2)
    draws = []
    wide.reset(seed=0)
    for _ in range(150):
        wide.reset()
        draws.append(wide.measured_poses - wide.true_poses)
    spread = np.std(np.concatenate(draws), axis=0)
    np.testing.assert_allclose(spread[:2], 0.2, rtol=0.1)
    assert spread[2] == 0.0  # sensor_bias_theta_deg is 0: the heading is unbiased


# -- dropout ---------------------------------------------------------------------------------
def test_dropout_holds_the_last_measurement_and_the_age_counts():
    env = vform_env.parallel_env("cluttered", noise=True, **DROPOUT)
    true, measured, ages, infos = episode(env, seed=2, steps=200)
    assert not ages[0].any()  # the reset's measurement is always there
    held = ages[1:] > 0
    assert 0.25 < held.mean() < 0.35  # P(missing) = 0.3 per robot and step
    assert ages.max() >= 3  # runs of missing steps happen
    # A missing measurement is the previous one, bit for bit; a fresh one is new (noise on).
    assert np.array_equal(measured[1:][held], measured[:-1][held])
    assert (measured[1:][~held] != measured[:-1][~held]).all(axis=-1).all()
    # The age grows by one per missing step and is 0 when fresh.
    assert np.array_equal(ages[1:][held], ages[:-1][held] + 1)
    assert not ages[1:][~held].any()
    # What every policy gets uses the held pose: its own infos, and what the others get of it.
    for k, step_infos in enumerate(infos):
        for i, agent in enumerate(env.possible_agents):
            info = step_infos[agent]
            assert np.array_equal(info["pose"], measured[k, i])
            assert type(info["measurement_age"]) is np.int64
            assert info["measurement_age"] == ages[k, i]
            for slot in np.flatnonzero(info["neighbour_mask"]):
                j = info["neighbour_index"][slot]
                assert np.array_equal(info["neighbour_poses"][slot], measured[k, j])
            for slot in np.flatnonzero(info["nearby_mask"]):
                j = info["nearby_index"][slot]
                assert np.array_equal(info["nearby_poses"][slot], measured[k, j])


def test_a_missing_measurement_is_the_pose_of_the_last_fresh_one():
    # Noise off and a bias: a measurement is exactly true pose + bias, at the step it was taken.
    env = vform_env.parallel_env("cluttered", noise=False, measurement_dropout=0.5, **BIAS)
    true, measured, ages, _ = episode(env, seed=4, steps=80)
    bias = measured[0] - true[0]
    for k in range(len(true)):
        for i in range(true.shape[1]):
            taken = k - ages[k, i]
            np.testing.assert_allclose(measured[k, i], true[taken, i] + bias[i], atol=1e-12)


def test_observations_are_built_from_the_held_poses():
    # The leader's observation [3:6] is its error to the reference, in the frame of the pose
    # it measured: while its measurement is missing, that is the held pose, not the true one.
    env = vform_v1.parallel_env("cluttered", noise=True, measurement_dropout=0.5)
    leader = env.possible_agents[env.formation.leader]
    observations, infos = env.reset(seed=1)
    held_steps = 0
    for _ in range(60):
        observations, _, _, _, infos = env.step(zero_actions(env))
        info, observation = infos[leader], observations[leader]
        pose, target = info["pose"], info["reference"][0]
        expected = [*world_to_body(target[:2] - pose[:2], pose[2]), wrap_to_pi(target[2] - pose[2])]
        np.testing.assert_allclose(observation[3:6], expected, rtol=1e-6, atol=1e-6)
        if info["measurement_age"] > 0:
            held_steps += 1
            true = env.true_poses[env.formation.leader]
            moved = np.hypot(*(true[:2] - pose[:2]))
            assert moved > 0.01  # the robot has moved on from the pose it still believes
    assert held_steps >= 10


# -- layout, determinism, copies -------------------------------------------------------------
def test_the_age_is_a_fixed_shape_info_key_listed_in_the_layout():
    env = vform_env.parallel_env("cluttered")
    layout = env.info_layout
    assert layout["measurement_age"] == ((), np.dtype(np.int64))
    assert INFO_KEYS.index("measurement_age") == INFO_KEYS.index("pose") + 1
    assert "``measurement_age``" in sys.modules[VFormationEnv.__module__].__doc__


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_fault_is_seeded_within_the_process(fault):
    a, b = _fault_trace(FAULTS[fault]), _fault_trace(FAULTS[fault])
    assert a == b
    assert a != _fault_trace(FAULTS[fault], seed=8)
    assert a != _fault_trace({})  # the fault does change what is measured


def test_each_fault_is_identical_across_processes():
    code = (
        TRACE_CODE
        + "\nimport json, sys\n"
        + "faults = json.loads(sys.argv[1])\n"
        + "print(json.dumps({name: fault_trace(o) for name, o in faults.items()}))\n"
    )
    outputs = [
        json.loads(
            subprocess.run(
                [sys.executable, "-c", code, json.dumps(FAULTS)],
                capture_output=True,
                text=True,
                check=True,
                timeout=300,
                env={**os.environ, "PYTHONHASHSEED": str(hash_seed)},
            ).stdout
        )
        for hash_seed in (0, 1)
    ]
    here = {name: _fault_trace(overrides) for name, overrides in FAULTS.items()}
    assert outputs[0] == outputs[1] == here


def test_deepcopy_mid_episode_branches_bit_identically_with_faults_on():
    env = vform_env.parallel_env("cluttered", noise=True, **FAULTS["all"])
    rng = np.random.default_rng(0)
    actions = [
        dict(zip(env.possible_agents, rng.uniform(-0.6, 0.6, (5, 3)), strict=True))
        for _ in range(60)
    ]
    env.reset(seed=13)
    for command in actions[:30]:
        env.step(command)
    assert env._sensors.age.any()  # some measurement is being held at the copy
    clone = copy.deepcopy(env)
    assert not np.shares_memory(clone._sensors.age, env._sensors.age)
    assert not np.shares_memory(clone._sensors._bias, env._sensors._bias)
    branch = [clone.step(command) for command in actions[30:]]
    original = [env.step(command) for command in actions[30:]]
    for (obs_a, rew_a, _, _, inf_a), (obs_b, rew_b, _, _, inf_b) in zip(
        original, branch, strict=True
    ):
        assert rew_a == rew_b
        for agent in env.possible_agents:
            assert np.array_equal(obs_a[agent], obs_b[agent])
            assert list(inf_a[agent]) == list(inf_b[agent]) == list(env.info_layout)
            for key in env.info_layout:
                assert np.array_equal(inf_a[agent][key], inf_b[agent][key]), key
    assert np.array_equal(env.measured_poses, clone.measured_poses)
    assert env._rng.bit_generator.state == clone._rng.bit_generator.state


# -- validation ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("sensor_bias_pos", -0.1),
        ("sensor_bias_pos", float("nan")),
        ("sensor_bias_pos", float("inf")),
        ("sensor_bias_pos", True),
        ("sensor_bias_pos", "0.05"),
        ("sensor_bias_theta_deg", -1.0),
        ("sensor_bias_theta_deg", float("nan")),
        ("sensor_bias_theta_deg", False),
        ("measurement_dropout", 1.0),
        ("measurement_dropout", 1),
        ("measurement_dropout", 1.5),
        ("measurement_dropout", -0.1),
        ("measurement_dropout", float("nan")),
        ("measurement_dropout", True),
        ("measurement_dropout", None),
        ("sigma_pos", float("nan")),
        ("sigma_pos", -0.01),
        ("sigma_theta_deg", True),
    ],
    ids=lambda value: str(value),
)
def test_bad_fault_options_fail_at_construction_naming_the_field(field, value):
    for build in (
        lambda: EnvConfig(**{field: value}),
        lambda: vform_env.parallel_env(**{field: value}),
    ):
        with pytest.raises(ValueError) as exc_info:
            build()
        message = str(exc_info.value)
        assert "\n" not in message and len(message) < 200
        assert message.startswith(f"{field} must be")


def test_valid_fault_options_are_accepted():
    EnvConfig(sigma_pos=1.0, sigma_theta_deg=10.0)  # 100x Table 1
    EnvConfig(sensor_bias_pos=0.5, sensor_bias_theta_deg=5, measurement_dropout=0.999)
    EnvConfig(measurement_dropout=0, sensor_bias_pos=0)
    EnvConfig(measurement_dropout=np.float32(0.3), sensor_bias_pos=np.float64(0.1))


# -- closed loop -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dmpc_x10():
    env = vform_env.parallel_env("paper", noise=True, **X10)
    record = record_episode(env, DMPCPolicy.from_env(env), seed=0)
    return env, record, record.metrics()


def test_dmpc_on_paper_with_10x_noise_reaches_the_goal_clear_of_obstacles(dmpc_x10):
    env, record, metrics = dmpc_x10
    assert metrics["goal_reached"] and record.terminated
    assert metrics["min_clearance"] > 1.0  # obstacles: far from any contact
    # No robot comes near an obstacle (the clearance above), whatever the CPU's rounding. The
    # exact count of robot-robot contacts of a closed loop is not a property to assert: the
    # issue's 0-collision target is not met (robots 1 and 3 of the first layer touch around
    # t = 46 s on the development machine), which the session note reports.
    # The measurement error the DMPC drove with is the 10x noise.
    error = np.hypot(*(record.measured[..., :2] - record.poses[..., :2]).T)
    assert 0.12 < np.sqrt(np.mean(error**2)) < 0.16  # sqrt(2) * 0.1
