"""SuperSuit's wrappers on the env, and its documented recipe for stable-baselines3.

``supersuit.normalize_obs_v0`` rescales each observation from its ``Box`` bounds to
``[0, 1]``, so it refuses a ``Box`` with infinite bounds; the env's bounds are finite and
its observations stay inside them. The SB3 recipe of SuperSuit's and PettingZoo's docs:
``pettingzoo_env_to_vec_env_v1`` (every agent a slot of a gymnasium vector env, one shared
policy) then ``concat_vec_envs_v1(..., base_class="stable_baselines3")``, and SB3's PPO
learns on it. SuperSuit's ``ConcatVecEnv`` has no ``seed()``, which SB3 calls for
``PPO(seed=...)`` and ``VecEnv.reset(seed=...)``: neither can be used with this recipe, so
nothing here is seeded and nothing asserted depends on the draw.
"""

from __future__ import annotations

import numpy as np
import supersuit
import torch
from gymnasium import spaces
from stable_baselines3 import PPO

import vform_env

SCENARIO = "cluttered"
EPISODE = 20  # control steps
COPIES = 2


def test_normalize_obs_maps_every_observation_into_the_unit_box():
    env = supersuit.normalize_obs_v0(vform_env.parallel_env(SCENARIO, max_steps=EPISODE))
    size = env.unwrapped.obs_size
    for agent in env.possible_agents:
        assert env.observation_space(agent) == spaces.Box(0.0, 1.0, (size,), np.float32)
    observations, _ = env.reset(seed=0)
    seen = [np.stack(list(observations.values()))]
    for _ in range(3 * EPISODE):  # through two resets
        if not env.agents:
            observations, _ = env.reset()
        else:
            actions = {agent: env.action_space(agent).sample() for agent in env.agents}
            observations, *_ = env.step(actions)
        seen.append(np.stack(list(observations.values())))
    seen = np.stack(seen)
    assert seen.shape == (3 * EPISODE + 1, len(env.possible_agents), size)
    assert np.isfinite(seen).all() and seen.min() >= 0.0 and seen.max() <= 1.0


def test_sb3_ppo_learns_on_supersuits_vector_env():
    env = supersuit.normalize_obs_v0(vform_env.parallel_env(SCENARIO, max_steps=EPISODE))
    n = len(env.possible_agents)
    venv = supersuit.pettingzoo_env_to_vec_env_v1(env)
    venv = supersuit.concat_vec_envs_v1(venv, COPIES, num_cpus=0, base_class="stable_baselines3")
    assert venv.num_envs == n * COPIES

    n_steps = 2 * EPISODE  # one rollout crosses an episode end in every copy
    model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=80, n_epochs=1, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=n_steps * venv.num_envs)

    assert model.num_timesteps == n_steps * venv.num_envs
    after = list(model.policy.parameters())
    assert all(torch.isfinite(p).all() for p in after)
    assert any(not torch.equal(b, a) for b, a in zip(before, after, strict=True))  # it updated
    observations = venv.reset()
    actions, _ = model.predict(observations, deterministic=True)
    assert observations.shape == (n * COPIES, env.unwrapped.obs_size)
    assert actions.shape == (n * COPIES, 3)
    venv.close()
