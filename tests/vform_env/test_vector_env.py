"""The vector env is B parallel envs, bit for bit, with gymnasium's autoreset semantics."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import vform_env
from vform_env import VectorVFormationEnv

# A lossy, delayed channel, noise and two failures: every source of state the env has.
HARD = {
    "max_steps": 23,
    "comm_delay": 1,
    "comm_loss": 0.3,
    "failures": ["robot_1@0.6:stop", "robot_2@1.2:remove"],
}


def _actions(rng, b, n, high):
    return rng.uniform(-1.3 * high, 1.3 * high, (b, n, 3))  # some clipped


def _check_row(vector, k, obs, rewards, terminations, truncations, infos, step):
    """Vector env row k against one parallel env's step results (its live agents)."""
    for name in step[0]:
        i = vector.possible_agents.index(name)
        assert np.array_equal(obs[k, i], step[0][name]), name
        assert rewards[k, i] == step[1][name], name
        assert terminations[k, i] == step[2][name], name
        assert truncations[k, i] == step[3][name], name
        for key, value in step[4][name].items():
            assert np.array_equal(infos[key][k, i], value), (name, key)
            assert infos[key].dtype == np.asarray(value).dtype, key


# VFormation-v1's reward and observations (the defaults are v2's).
V1 = {"reward": "paper", "observation": "v1"}


@pytest.mark.parametrize(
    "options",
    [{"max_steps": 17}, HARD, {"max_steps": 17, **V1}, {**HARD, **V1}],
    ids=["plain", "conditions", "plain-v1", "conditions-v1"],
)
def test_equals_independent_parallel_envs_step_for_step(options):
    vector = _compare(options)
    # An ideal channel is sensed in one batch for every env (vform_env.batched), a lossy
    # one env by env.
    assert all(_batched(vector)) == ("comm_loss" not in options)


# Batched sensing (vform_env.batched) with a sensor bias, and a failure, after which an env
# is sensed on its own; `mixed` senses env 1 on its own throughout, so that every step mixes
# both paths (the batch then covers a subset of the rows).
BATCHED = {"max_steps": 17, "sensor_bias_pos": 0.05, "failures": ["robot_1@0.6:stop"]}


@pytest.mark.parametrize("mixed", [False, True], ids=["batched", "mixed"])
def test_batched_sensing_equals_parallel_envs(mixed):
    vector = _compare(BATCHED, unbatched=(1,) if mixed else ())
    assert sum(_batched(vector)) == 3 - mixed


@pytest.mark.parametrize("options", [{}, V1], ids=["v2", "v1"])
def test_batched_sensing_with_obstacles_in_view(options):
    """On the warehouse the robots see rack and pillar cells from the start: the batch's
    per-robot cell lists (vform_env.gridcache) answer as each env's own, across resets."""
    vector = _compare({"max_steps": 15, **options}, scenario="warehouse")
    assert all(_batched(vector))


def test_random_starts_and_moving_discs_equal_parallel_envs():
    """Episodes that start part-way along the path (their own stream, resets included) and
    moving discs in the free-range sectors: the vector env is still the parallel envs."""
    vector = _compare({"max_steps": 9, "random_start": 0.7})
    assert any(env._start_row > 0 for env in vector.envs)
    _compare({"max_steps": 9, "obs_moving": 2}, scenario="forest-moving")


def _batched(vector) -> list[bool]:
    """Whether each env is sensed with a batch (vform_env.batched)."""
    return [vector._batch_of[id(env)] is not None for env in vector.envs]


def _compare(options, unbatched=(), scenario="paper"):
    """Steps a vector env of 3 envs beside 3 parallel envs and checks every row, every step
    (envs ``unbatched`` are sensed one by one); returns the vector env."""
    b, seed = 3, 40
    vector = VectorVFormationEnv(scenario, num_envs=b, **options)
    for k in unbatched:
        vector._batch_of[id(vector.envs[k])] = None
    envs = [vform_env.parallel_env(scenario, **options) for _ in range(b)]
    seen = 0
    n = vector.num_robots
    high = envs[0].action_space("robot_0").high
    obs, infos = vector.reset(seed=seed)
    for k, env in enumerate(envs):
        o, i = env.reset(seed=seed + k)
        _check_row(
            vector,
            k,
            obs,
            np.zeros((b, n)),
            np.zeros((b, n), bool),
            np.zeros((b, n), bool),
            infos,
            (o, dict.fromkeys(o, 0.0), dict.fromkeys(o, False), dict.fromkeys(o, False), i),
        )
    rng = np.random.default_rng(1)
    ended = [False] * b
    episodes = failed_rows = 0
    for _ in range(2 * options["max_steps"] + 5):
        actions = _actions(rng, b, n, high)
        obs, rewards, terminations, truncations, infos = vector.step(actions)
        for k, env in enumerate(envs):
            if ended[k]:  # NEXT_STEP: this step reset env k, with its streams going on
                o, i = env.reset()
                assert not rewards[k].any() and not terminations[k].any()
                _check_row(
                    vector,
                    k,
                    obs,
                    rewards,
                    terminations,
                    truncations,
                    infos,
                    (o, dict.fromkeys(o, 0.0), dict.fromkeys(o, False), dict.fromkeys(o, False), i),
                )
                ended[k] = False
                continue
            step = env.step({a: actions[k, env.agent_name_mapping[a]] for a in env.agents})
            _check_row(vector, k, obs, rewards, terminations, truncations, infos, step)
            seen += int(infos["obstacle_mask"][k].sum())
            for i, name in enumerate(vector.possible_agents):
                if name not in step[0]:  # failed on an earlier step: no reward, terminated
                    assert terminations[k, i] and rewards[k, i] == 0.0 and not truncations[k, i]
                    failed_rows += 1
            ended[k] = not env.agents
            episodes += ended[k]
    assert episodes >= b  # every env ended and was reset at least once
    assert (failed_rows > 0) == ("failures" in options)
    # The warehouse's robots see cells from the start; the paper's start sees none (a
    # random start may).
    if scenario == "warehouse":
        assert seen > 0
    elif scenario == "paper" and "random_start" not in options:
        assert seen == 0
    return vector


def test_same_step_autoreset_keeps_the_final_observation():
    vector = VectorVFormationEnv("paper", num_envs=2, max_steps=5, autoreset_mode="SameStep")
    twin = VectorVFormationEnv("paper", num_envs=2, max_steps=5)
    obs, _ = vector.reset(seed=3)
    twin.reset(seed=3)
    zeros = np.zeros((2, vector.num_robots, 3))
    for t in range(5):
        obs, _, _, truncations, infos = vector.step(zeros)
        twin_obs, _, _, _, twin_infos = twin.step(zeros)
        if t < 4:
            assert not infos["_final_obs"].any()
            assert np.array_equal(obs, twin_obs)
    assert truncations.all() and infos["_final_obs"].all()
    # The ending step's observation is kept aside and the reset one returned instead.
    assert np.array_equal(infos["final_obs"], twin_obs)
    assert np.array_equal(infos["final_info"]["pose"], twin_infos["pose"])
    assert (infos["time"] == 0.0).all() and (infos["final_info"]["time"] > 0).all()
    assert vector.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP


def test_disabled_autoreset_refuses_an_ended_env():
    vector = VectorVFormationEnv("paper", num_envs=2, max_steps=2, autoreset_mode="Disabled")
    vector.reset(seed=0)
    zeros = np.zeros((2, vector.num_robots, 3))
    vector.step(zeros)
    _, _, _, truncations, _ = vector.step(zeros)
    assert truncations.all()
    with pytest.raises(RuntimeError, match="reset"):
        vector.step(zeros)


def test_spaces_seeds_and_copies():
    vector = VectorVFormationEnv("paper", num_envs=3, sigma_pos=0.05, copy=False)
    assert vector.observation_space.shape == (3, vector.num_robots, vector.envs[0].obs_size)
    assert vector.action_space.shape == (3, vector.num_robots, 3)
    assert vector.single_action_space.contains(
        vector.single_action_space.sample().astype(np.float32)
    )
    a, _ = vector.reset(seed=7)
    a = a.copy()
    b, _ = vector.reset(seed=[7, 8, 9])
    assert np.array_equal(a, b)
    assert not np.array_equal(a[0], a[1])  # noise: each env its own seed
    # Unseeded copies draw their own noise, not a replay of one another's.
    c, _ = VectorVFormationEnv("paper", num_envs=2, sigma_pos=0.05).reset()
    assert not np.array_equal(c[0], c[1])
    assert vector.observation_space.contains(b)


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        (np.zeros((2, 5, 2)), "shape"),
        (np.zeros((2, 5, 3), dtype=bool), "real numbers"),
        (np.full((2, 5, 3), np.nan), "env 0, robot_0"),
    ],
)
def test_bad_actions_one_line(actions, message):
    vector = VectorVFormationEnv("paper", num_envs=2)
    vector.reset(seed=0)
    with pytest.raises(ValueError, match=message) as error:
        vector.step(actions)
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"num_envs": 0}, "num_envs"), ({"autoreset_mode": "later"}, "autoreset_mode")],
)
def test_bad_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        VectorVFormationEnv("paper", **kwargs)
