"""TorchRL's PettingZoo wrapper on the env, as TorchRL documents it.

``torchrl.envs.libs.pettingzoo.PettingZooWrapper(env=...)`` around ``vform_env.parallel_env``
(and around the AEC ``vform_env.env``, which TorchRL needs ``use_mask=True`` for), then
``torchrl.envs.utils.check_env_specs`` and a rollout. The wrapper builds one spec per info
key from the first reset's infos (``torch.as_tensor(value).shape``) and writes every later
step's infos into tensors of those shapes, so it needs the infos to be numbers whose shapes
never change. By default it groups agents by the name before the last ``_``: all robots are
the one group ``"robot"``, their tensors stacked along a dimension of size N.
"""

from __future__ import annotations

import torch
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType, check_env_specs

import vform_env

SCENARIO = "cluttered"
EPISODE = 25  # control steps
STEPS = 60  # two episodes end and the third starts


def test_parallel_specs_check_and_rollout_across_resets():
    base = vform_env.parallel_env(SCENARIO, max_steps=EPISODE)
    n, size = len(base.possible_agents), base.obs_size
    env = PettingZooWrapper(env=base, return_state=True, seed=0)
    assert env.group_map == {"robot": base.possible_agents}
    check_env_specs(env, seed=0)

    rollout = env.rollout(STEPS, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([STEPS])
    after = rollout["next"]
    assert after["robot", "observation"].shape == (STEPS, n, size)
    assert after["robot", "reward"].shape == (STEPS, n, 1)
    assert rollout["robot", "action"].shape == (STEPS, n, 3)
    assert after["state"].shape == (STEPS, *base.state_space.shape)
    for key in ("observation", "reward"):
        assert torch.isfinite(after["robot", key]).all(), key
    assert torch.isfinite(after["state"]).all()
    # Every info key of the env is a tensor with a fixed shape, finite at every step.
    _, expected = vform_env.parallel_env(SCENARIO, max_steps=EPISODE).reset(seed=0)
    infos = after["robot", "info"]
    assert set(infos.keys()) == set(expected[base.possible_agents[0]])
    for key, value in infos.items(include_nested=True, leaves_only=True):
        assert value.shape[:2] == (STEPS, n), key
        assert torch.isfinite(value.float()).all(), key
    # Truncated at steps 25 and 50 (TorchRL resets within the step that ends an episode).
    assert after["done"].sum() == 2 and not after["terminated"].any()
    assert (after["robot", "truncated"].squeeze(-1).sum(dim=1) % n == 0).all()
    # The actions sampled from the spec stay inside the env's action box.
    high = torch.as_tensor(base.action_space(base.possible_agents[0]).high)
    assert (rollout["robot", "action"].abs() <= high).all()


def test_aec_env_one_group_per_agent():
    base = vform_env.env(SCENARIO, max_steps=EPISODE)
    env = PettingZooWrapper(
        env=base, use_mask=True, group_map=MarlGroupMapType.ONE_GROUP_PER_AGENT, seed=0
    )
    agents = base.possible_agents
    assert env.group_map == {agent: [agent] for agent in agents}
    check_env_specs(env, seed=0)

    turns = len(agents) * EPISODE * 5 // 2  # two and a half episodes of N turns a step
    rollout = env.rollout(turns, break_when_any_done=False)
    # One agent acts per turn, in order; the mask says which.
    acting = torch.stack([rollout[agent, "mask"].reshape(turns) for agent in agents], dim=1)
    assert (acting.sum(dim=1) == 1).all()
    assert (acting[: len(agents)] == torch.eye(len(agents), dtype=torch.bool)).all()
    assert rollout["next", "done"].sum() == 2
    for agent in agents:
        assert torch.isfinite(rollout["next", agent, "observation"]).all()
