"""gymnasium's vector API on the follower view, as gymnasium documents it.

``gymnasium.make_vec("vform/Follower-v0", num_envs=2, vectorization_mode=...)`` (the id is
registered by ``import baselines``) and ``SyncVectorEnv`` / ``AsyncVectorEnv`` built from
env constructors, nothing of ours in between. ``make_vec`` hands its workers the spec, whose
entry point imports the env's module; a constructor of one's own run in a spawned worker
names the registering module in the id (``"baselines:vform/Follower-v0"``). Vector envs
stack every info key into one array per key across the sub-envs (``vector_env._add_info``),
which needs each key to keep one shape for the whole run; episodes end and auto-reset along
the way, so shapes after a reset are checked too.
"""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

import baselines

NUM_ENVS = 2
STEPS = 300
EPISODE = 100  # control steps: 300 steps see two episodes end and a third begin
# A corridor: walls within the obstacle radius, so the obstacle slots of the infos fill up.
SCENARIO = "corridor"


def stacked_shapes(infos: dict, prefix: str = "") -> dict[str, tuple]:
    """``{key: shape}`` of a vector env's infos, nested dicts flattened to ``a.b`` keys."""
    shapes = {}
    for key, value in infos.items():
        if key.startswith("_"):
            continue  # gymnasium's "env i reported this key" masks
        name = prefix + key
        if isinstance(value, dict):
            shapes.update(stacked_shapes(value, name + "."))
            continue
        assert isinstance(value, np.ndarray), f"{name}: {type(value).__name__}, not stacked"
        assert value.dtype != object, f"{name}: stacked as objects, not numbers"
        assert value.shape[0] == NUM_ENVS, f"{name}: shape {value.shape}"
        assert infos[f"_{key}"].all(), f"{name}: missing from some sub-envs"
        assert np.isfinite(value.astype(float)).all(), f"{name}: not finite"
        shapes[name] = value.shape
    return shapes


def run(envs: gymnasium.vector.VectorEnv) -> None:
    """Random actions for STEPS steps; checks what every step returns."""
    observations, infos = envs.reset(seed=0)
    envs.action_space.seed(0)
    shapes = stacked_shapes(infos)
    assert shapes, "no infos"
    ended = np.zeros(NUM_ENVS, dtype=int)
    for step in range(STEPS):
        observations, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
        assert observations.shape == (NUM_ENVS, *envs.single_observation_space.shape)
        assert np.isfinite(observations).all() and np.isfinite(rewards).all()
        assert stacked_shapes(infos) == shapes, f"info shapes changed at step {step}"
        assert not terminated.any()  # random actions do not bring the V to its goal
        ended += truncated
    envs.close()
    # Truncated at steps 100 and 201 (gymnasium's next-step auto-reset spends step 101 on
    # the reset), the third episode still running at 300.
    np.testing.assert_array_equal(ended, [2, 2])


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec(mode):
    envs = gymnasium.make_vec(
        baselines.FOLLOWER_ENV_ID,
        num_envs=NUM_ENVS,
        vectorization_mode=mode,
        scenario=SCENARIO,
        max_steps=EPISODE,
    )
    assert isinstance(envs, SyncVectorEnv if mode == "sync" else AsyncVectorEnv)
    run(envs)


def test_sync_vector_env():
    make = functools.partial(
        gymnasium.make, baselines.FOLLOWER_ENV_ID, scenario=SCENARIO, max_steps=EPISODE
    )
    run(SyncVectorEnv([make] * NUM_ENVS))


def test_async_vector_env_in_spawned_workers():
    # A spawned worker (the default start method on macOS and Windows, and in any process
    # that imported torchrl, which sets it) starts from a fresh interpreter where nothing
    # registered the id: gymnasium's "module:id" form imports the registering module first.
    make = functools.partial(
        gymnasium.make,
        f"baselines:{baselines.FOLLOWER_ENV_ID}",
        scenario=SCENARIO,
        max_steps=EPISODE,
    )
    run(AsyncVectorEnv([make] * NUM_ENVS, context="spawn"))
