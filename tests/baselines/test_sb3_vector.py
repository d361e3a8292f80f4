"""The vector-env SB3 adapter gives SB3 exactly what the per-env adapter gives it."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.sb3 import AgentVecEnv
from baselines.sb3_vector import VectorAgentVecEnv
from baselines.training_envs import EnvFactory, make_training_env, training_vector_env
from vform_env import VectorVFormationEnv, suites


def _same_infos(ours: list[dict], theirs: list[dict]) -> None:
    assert len(ours) == len(theirs)
    for mine, other in zip(ours, theirs, strict=True):
        assert mine.keys() == other.keys()
        for key in mine:
            assert np.array_equal(mine[key], other[key]), key


def test_vector_adapter_equals_the_per_env_adapter_across_task_cycles_and_resets():
    tasks = tuple(suites.suite("smoke"))[:2]  # open, corridor: each slot cycles over both
    n_envs, max_steps = 3, 12
    old = AgentVecEnv([EnvFactory(tasks, {}, max_steps, start=k) for k in range(n_envs)])
    new = VectorAgentVecEnv(training_vector_env(tasks, n_envs, {}, max_steps))
    assert new.num_envs == old.num_envs and new.observation_space == old.observation_space
    # Each task's envs are sensed in one batch (vform_env.batched), the old adapter's one by one.
    assert len(new.vector._batches) == len(tasks)
    for env in (old, new):
        env.seed(5)
    obs_old, obs_new = old.reset(), new.reset()
    assert np.array_equal(obs_old, obs_new)
    _same_infos(new.reset_infos, old.reset_infos)
    rng = np.random.default_rng(0)
    high = old.action_space.high
    dones = 0
    for _ in range(3 * max_steps + 2):
        actions = rng.uniform(-high, high, (old.num_envs, 3)).astype(np.float32)
        o1, r1, d1, i1 = old.step(actions)
        o2, r2, d2, i2 = new.step(actions)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
        _same_infos(i2, i1)
        _same_infos(new.reset_infos, old.reset_infos)
        dones += int(d1.sum())
    assert dones >= 2 * old.num_envs  # every slot ended (and was reset) at least twice
    old.close()
    new.close()


def test_make_training_env_in_process_runs_on_the_vector_env():
    tasks = tuple(suites.suite("smoke"))[:1]
    env = make_training_env(tasks, 2, max_steps=5, processes=False)
    assert isinstance(env.venv.venv, VectorAgentVecEnv)
    env.seed(0)
    obs = env.reset()
    assert obs.shape == (2 * 5, env.observation_space.shape[0])
    env.close()


def test_vector_adapter_needs_same_step_autoreset():
    with pytest.raises(ValueError, match="SAME_STEP"):
        VectorAgentVecEnv(VectorVFormationEnv("open", num_envs=1))


def test_tasks_with_other_action_bounds_cycle_in_one_vector_env():
    """`warehouse` flies at length scale 0.25 (speeds x 0.25): each env clips to its own
    bounds, the vector env's space holds them all, and SB3 sees what the per-env adapter
    gives (sub-envs starting on either task)."""
    standard = {entry.scenario: entry for entry in suites.suite("standard")}
    tasks = (standard["open"], standard["warehouse"])
    vector = training_vector_env(tasks, 2, {}, 8)  # slots starting on either task
    assert vector.single_action_space.high.max() > vector.envs[1]._spaces.action_high.max()
    highs = [env._spaces.action_high for slot in vector._slots for env in slot]
    assert min(h[0] for h in highs) < max(h[0] for h in highs)
    assert np.array_equal(vector.single_action_space.high[0], np.max(highs, axis=0))
    old = AgentVecEnv([EnvFactory(tasks, {}, 8, start=k) for k in range(2)])
    new = VectorAgentVecEnv(vector)
    for env in (old, new):
        env.seed(1)
    assert np.array_equal(old.reset(), new.reset())
    actions = np.full((old.num_envs, 3), 0.9, dtype=np.float32)  # clipped in the warehouse
    for _ in range(20):  # open, then warehouse after 8 steps, then open again
        o1, r1, d1, _ = old.step(actions)
        o2, r2, d2, _ = new.step(actions)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
