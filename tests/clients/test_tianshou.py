"""tianshou's multi-agent recipe on the env, as tianshou 2.x documents it.

``tianshou.env.pettingzoo_env.PettingZooEnv`` wraps the AEC ``vform_env.env`` (tianshou's
multi-agent support is turn-based: one agent acts per step); one algorithm per agent goes
into ``MultiAgentOffPolicyAlgorithm``, which dispatches each turn to the acting agent's
policy by ``obs.agent_id``; a ``Collector`` steps a ``DummyVectorEnv`` of them into a
``VectorReplayBuffer``. tianshou's own random algorithm samples masked discrete actions, so
the random policies here are the same few lines for a ``Box`` (uniform samples). The
buffer stores every info key as one array over all steps, so it needs the infos to be
numbers whose shapes never change.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from tianshou.algorithm import MultiAgentOffPolicyAlgorithm
from tianshou.algorithm.algorithm_base import OffPolicyAlgorithm, Policy, TrainingStats
from tianshou.data import Batch, Collector, CollectStats, VectorReplayBuffer
from tianshou.env import DummyVectorEnv
from tianshou.env.pettingzoo_env import PettingZooEnv

import vform_env

SCENARIO = "cluttered"
EPISODE = 20  # control steps: 20 cycles of N turns
NUM_ENVS = 2
STEPS = 300  # turns, split evenly over the envs


class UniformRandom(OffPolicyAlgorithm):
    """Acts uniformly at random in a ``Box``; learns nothing."""

    class Policy(Policy):
        def forward(self, batch: Batch, state=None, **kwargs) -> Batch:
            return Batch(act=np.stack([self.action_space.sample() for _ in range(len(batch))]))

    def __init__(self, action_space: gymnasium.spaces.Box) -> None:
        super().__init__(policy=self.Policy(action_space))

    def _update_with_batch(self, batch: Batch) -> TrainingStats:
        return TrainingStats()


def make_env() -> PettingZooEnv:
    return PettingZooEnv(vform_env.env(SCENARIO, max_steps=EPISODE))


def test_collector_with_random_policies():
    env = make_env()
    agents = env.agents
    n = len(agents)
    algorithm = MultiAgentOffPolicyAlgorithm(
        algorithms=[UniformRandom(env.action_space) for _ in agents], env=env
    )
    envs = DummyVectorEnv([make_env] * NUM_ENVS)
    envs.seed(0)
    buffer = VectorReplayBuffer(1000, NUM_ENVS)
    collector = Collector[CollectStats](algorithm, envs, buffer)

    stats = collector.collect(n_step=STEPS, reset_before_collect=True)

    assert stats.n_collected_steps == STEPS and len(buffer) == STEPS
    # Each env took 150 turns: one whole episode of EPISODE cycles of n turns each.
    assert stats.n_collected_episodes == NUM_ENVS
    np.testing.assert_array_equal(stats.lens, [EPISODE * n] * NUM_ENVS)
    data, _ = buffer.sample(0)  # everything stored
    assert data.obs.obs.shape == (STEPS, *env.observation_space.shape)
    assert data.act.shape == (STEPS, *env.action_space.shape)
    assert data.rew.shape == (STEPS, n)  # every agent's last reward, each turn
    assert np.isfinite(data.obs.obs).all() and np.isfinite(data.rew).all()
    assert np.all(np.abs(data.act) <= env.action_space.high)
    # Turns go round the agents in order in each env.
    first_env = data.obs.agent_id[: STEPS // NUM_ENVS]
    assert list(first_env[: 2 * n]) == agents * 2
    assert data.truncated.sum() == NUM_ENVS and not data.terminated.any()
    # The infos were stored as numbers, one array per key over all turns.
    _, expected = vform_env.parallel_env(SCENARIO, max_steps=EPISODE).reset(seed=0)
    assert set(expected[agents[0]]) <= set(data.info.keys())
    for key in expected[agents[0]]:
        value = data.info[key]
        assert isinstance(value, np.ndarray) and value.dtype != object, key
        assert value.shape[0] == STEPS and np.isfinite(value.astype(float)).all(), key
