"""The single-agent gymnasium view: one learner follower among DMPC teammates."""

from __future__ import annotations

import importlib
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import PPO

import baselines
from baselines.gym_follower import FollowerEnv


def test_registered_once_and_made_by_id():
    assert baselines.FOLLOWER_ENV_ID == "vform/Follower-v0"
    spec = gymnasium.spec("vform/Follower-v0")
    importlib.reload(baselines)  # a second registration attempt is a no-op, not an error
    assert gymnasium.spec("vform/Follower-v0") is spec
    env = gymnasium.make("vform/Follower-v0", scenario="corridor", max_steps=20)
    assert isinstance(env.unwrapped, FollowerEnv)
    env.close()


def test_passes_the_gymnasium_env_checker():
    env = FollowerEnv("corridor", max_steps=30)
    with warnings.catch_warnings():
        # Not even a warning: the observation Box is finite (v0's infinite bounds warned).
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    assert env.follower == "robot_0" and env.parallel.formation.layer[0] == 2


def test_learner_drives_its_robot_and_the_dmpc_the_rest():
    env = FollowerEnv("open", max_steps=25)
    obs, info = env.reset(seed=4)
    assert obs.shape == env.observation_space.shape and info["layer"] == 2
    still = np.zeros(3, dtype=np.float32)
    steps, rewards = 0, []
    while True:
        obs, reward, terminated, truncated, info = env.step(still)
        steps += 1
        rewards.append(reward)
        np.testing.assert_array_equal(env.parallel.commands[0], still)
        if terminated or truncated:
            break
    assert truncated and not terminated and steps == 25
    # The DMPC moved the rest of the V along the reference while the learner stood still,
    # so its own error (and cost) grew.
    assert np.abs(env.parallel.commands[2]).sum() > 0
    assert rewards[-1] < rewards[0] < 0
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(still)


def test_choosing_the_follower():
    assert FollowerEnv("open", follower="robot_3", max_steps=5).follower == "robot_3"
    with pytest.raises(ValueError, match="leader"):
        FollowerEnv("open", follower="robot_2")
    with pytest.raises(ValueError, match="unknown follower"):
        FollowerEnv("open", follower="robot_9")
    assert FollowerEnv("open", num_robots=3, max_steps=5).follower == "robot_0"


def test_ppo_trains_on_it_directly():
    env = FollowerEnv("open", max_steps=50)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=192)
    assert model.num_timesteps == 192
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)


def test_gymnasium_vector_envs_stack_its_infos():
    # v0's infos changed shape within ~25 steps ("could not broadcast (0,3) into (1,3)"):
    # now every entry keeps one shape, so the vector env stacks them step after step.
    envs = gymnasium.vector.SyncVectorEnv(
        [lambda: FollowerEnv("paper", max_steps=40) for _ in range(2)]
    )
    try:
        _, infos = envs.reset(seed=0)
        actions = np.zeros((2, 3), dtype=np.float32)
        for _ in range(40):
            _, _, _, _, infos = envs.step(actions)
        single = FollowerEnv("paper", max_steps=2).parallel.info_layout
        for key, (shape, dtype) in single.items():
            assert infos[key].shape == (2, *shape) and infos[key].dtype == dtype, key
    finally:
        envs.close()
