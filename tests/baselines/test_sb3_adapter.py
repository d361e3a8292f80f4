"""The agent-slot VecEnv adapter: seeding, truncation, terminal observations, workers."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv

import vform_env
from baselines.sb3 import DEFAULT_INFO_KEYS, AgentVecEnv, SubprocAgentVecEnv, make_vec_env
from baselines.train import TaskCycle


def _open_env(max_steps: int = 10):
    # A partial of an installed function pickles by reference into worker processes.
    return functools.partial(vform_env.parallel_env, "open", max_steps=max_steps)


def _rollout(venv, seed: int, steps: int, action_seed: int = 0):
    venv.seed(seed)
    obs = [venv.reset()]
    rewards, dones, infos = [], [], []
    rng = np.random.default_rng(action_seed)
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (venv.num_envs, 3)).astype(np.float32)
        o, r, d, i = venv.step(actions)
        obs.append(o)
        rewards.append(r)
        dones.append(d)
        infos.append(i)
    return np.array(obs), np.array(rewards), np.array(dones), infos


class _FakeV(ParallelEnv):
    """Three agents; ends at step ``end`` (terminated, or truncated), or desynchronised."""

    metadata = {"name": "fake_v"}  # noqa: RUF012 (a test double)
    render_mode = None

    def __init__(self, end: int = 3, how: str = "terminate") -> None:
        self.possible_agents = ["a", "b", "c"]
        self.agents: list[str] = []
        self.end, self.how = end, how
        self._space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._action = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)

    def observation_space(self, agent):
        return self._space

    def action_space(self, agent):
        return self._action

    def _obs(self):
        return {a: np.full(2, self.t + i, dtype=np.float32) for i, a in enumerate(self.agents)}

    def reset(self, seed=None, options=None):
        self.agents, self.t = list(self.possible_agents), 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        obs = self._obs()
        over = self.t >= self.end
        term = dict.fromkeys(self.agents, over and self.how == "terminate")
        trunc = dict.fromkeys(self.agents, over and self.how == "truncate")
        if over and self.how == "desync":
            term["a"] = True
        infos = {a: {"collisions": 0} for a in self.agents}
        if over and self.how != "desync":
            self.agents = []
        return obs, dict.fromkeys(obs, 1.0), term, trunc, infos


def test_slots_are_agents_of_sub_envs():
    venv = AgentVecEnv([_open_env(), _open_env()])
    try:
        assert venv.num_envs == 10 and venv.num_agents == 5 and venv.num_sub_envs == 2
        assert venv.observation_space.shape == (45,)
        assert venv.seed(7) == [7] * 5 + [8] * 5
        obs = venv.reset()
        assert obs.shape == (10, 45) and obs.dtype == np.float32
        assert venv.get_attr("max_steps", indices=[0, 9]) == [10, 10]
        assert venv.env_method("observation_space", "robot_0", indices=3)[0].shape == (45,)
        assert venv.env_is_wrapped(object) == [False] * 10
    finally:
        venv.close()


def test_same_seed_same_actions_give_identical_rollouts_across_resets():
    a, b = AgentVecEnv([_open_env(), _open_env()]), AgentVecEnv([_open_env(), _open_env()])
    try:
        first, second = _rollout(a, 7, 25), _rollout(b, 7, 25)
        # 25 steps of a 10-step episode: two auto-resets happened on the way.
        assert first[2][:, 0].sum() == 2
        for x, y in zip(first[:3], second[:3], strict=True):
            np.testing.assert_array_equal(x, y)
        # The seed really reaches the env: another one changes the measurement noise.
        other = _rollout(a, 8, 25)
        assert not np.array_equal(first[0], other[0])
        # Sub-env 1 was seeded 8: it replays what sub-env 0 saw under seed 8.
        np.testing.assert_array_equal(first[0][0, 5:], other[0][0, :5])
    finally:
        a.close()
        b.close()


def test_truncation_is_a_time_limit_with_terminal_observation():
    venv = AgentVecEnv([_open_env(5)])
    direct = _open_env(5)()
    try:
        venv.seed(3)
        venv.reset()
        observations, _ = direct.reset(seed=3)
        for step in range(5):
            actions = np.full((5, 3), 0.2 * step, dtype=np.float32)
            obs, rewards, dones, infos = venv.step(actions)
            observations, reward, _, truncations, _ = direct.step(
                dict(zip(direct.possible_agents, actions, strict=True))
            )
            np.testing.assert_allclose(rewards, [reward[a] for a in direct.possible_agents])
        assert dones.all() and all(truncations.values())
        for j, agent in enumerate(direct.possible_agents):
            assert infos[j]["TimeLimit.truncated"] is True
            np.testing.assert_array_equal(infos[j]["terminal_observation"], observations[agent])
            # The env's reward terms (v2's: the learning reward's) and its contacts.
            expected = {k for k in DEFAULT_INFO_KEYS if k in direct.info_layout}
            assert len(expected) == 7 and set(infos[j]) >= expected
        # The auto-reset continues the env's noise stream (seed=None), as a direct reset does.
        restarted, _ = direct.reset()
        np.testing.assert_array_equal(obs, np.stack([restarted[a] for a in direct.agents]))
    finally:
        venv.close()


def test_termination_is_not_a_time_limit():
    venv = AgentVecEnv([lambda: _FakeV(3, "terminate"), lambda: _FakeV(4, "truncate")])
    venv.reset()
    for _ in range(3):
        obs, _, dones, infos = venv.step(np.zeros((6, 3)))
    assert dones.tolist() == [True] * 3 + [False] * 3
    assert [i["TimeLimit.truncated"] for i in infos[:3]] == [False] * 3
    np.testing.assert_array_equal(infos[1]["terminal_observation"], [4.0, 4.0])
    np.testing.assert_array_equal(obs[1], [1.0, 1.0])  # already the next episode's start
    _, _, dones, infos = venv.step(np.zeros((6, 3)))
    assert dones.tolist() == [False] * 3 + [True] * 3
    assert all(i["TimeLimit.truncated"] for i in infos[3:])


def test_agents_ending_apart_are_refused():
    venv = AgentVecEnv([lambda: _FakeV(2, "desync")])
    venv.reset()
    venv.step(np.zeros((3, 3)))
    with pytest.raises(RuntimeError, match="terminate and truncate together"):
        venv.step(np.zeros((3, 3)))


def test_sub_envs_must_match():
    with pytest.raises(ValueError, match="sub-env 1 differs"):
        AgentVecEnv([_open_env(), lambda: _FakeV()])


def test_task_cycle_alternates_scenarios_reproducibly():
    def cycle():
        return TaskCycle([_open_env(4)(), vform_env.parallel_env("corridor", max_steps=4)])

    a, b = AgentVecEnv([cycle]), AgentVecEnv([cycle])
    first, second = _rollout(a, 1, 12), _rollout(b, 1, 12)
    np.testing.assert_array_equal(first[0], second[0])
    names = []
    for _ in range(3):
        a.reset()
        names.append(a.get_attr("current")[0].scenario.name)
    assert names[0] != names[1] and names[0] == names[2]


def test_worker_processes_agree_with_in_process():
    local = make_vec_env([_open_env(), _open_env()], processes=False)
    remote = make_vec_env([_open_env(), _open_env()], processes=True)
    try:
        assert isinstance(remote, SubprocAgentVecEnv) and type(local) is AgentVecEnv
        first, second = _rollout(local, 11, 23), _rollout(remote, 11, 23)
        for x, y in zip(first[:3], second[:3], strict=True):
            np.testing.assert_array_equal(x, y)
        for x, y in zip(first[3][-1], second[3][-1], strict=True):
            assert x.keys() == y.keys()
        assert remote.get_attr("max_steps", indices=7) == [10]
    finally:
        local.close()
        remote.close()
    assert all(not p.is_alive() for p in remote.processes)


def test_a_worker_that_cannot_build_its_env_reports_why():
    with pytest.raises(RuntimeError, match="unknown scenario 'atlantis'"):
        SubprocAgentVecEnv([functools.partial(vform_env.parallel_env, "atlantis")])


def test_auto_uses_workers_only_with_spare_cores(monkeypatch):
    import baselines.sb3 as sb3

    monkeypatch.setattr(sb3.os, "cpu_count", lambda: 2)
    two = make_vec_env([_open_env(), _open_env()])
    assert type(two) is AgentVecEnv
    two.close()
    monkeypatch.setattr(sb3.os, "cpu_count", lambda: 8)
    spare = make_vec_env([_open_env(), _open_env()])
    try:
        assert isinstance(spare, SubprocAgentVecEnv)
    finally:
        spare.close()
