"""The lossy, delayed channel (issue 12, item 2): what a robot learns from another robot arrives
late or not at all, with its age, for every policy alike; seeded and deterministic."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import vform_env
from vform_env.channel import Channel

TRACE = """
import hashlib, json, sys
import numpy as np
import vform_env
env = vform_env.parallel_env("cluttered", **json.loads(sys.argv[1]))
digest = hashlib.sha256()
observations, infos = env.reset(seed=3)
for k in range(60):
    actions = {a: np.full(3, 0.2) for a in env.agents}
    observations, _, _, _, infos = env.step(actions)
    for a in env.possible_agents:
        digest.update(observations[a].tobytes())
        digest.update(infos[a]["neighbour_age"].tobytes())
print(digest.hexdigest())
"""


def _run(options: dict, steps: int = 60, seed: int = 3):
    env = vform_env.parallel_env("cluttered", **options)
    observations, infos = env.reset(seed=seed)
    ages, obs = [], []
    for _ in range(steps):
        actions = {a: np.full(3, 0.2) for a in env.agents}
        observations, _, _, _, infos = env.step(actions)
        ages.append(np.array([infos[a]["neighbour_age"] for a in env.possible_agents]))
        obs.append(np.array([observations[a] for a in env.possible_agents]))
    return env, np.array(ages), np.array(obs), infos


def test_default_channel_delivers_everything_at_once_as_before():
    env, ages, _, infos = _run({})
    assert not ages.any()
    measured = env.measured_poses
    for agent in env.possible_agents:
        info = infos[agent]
        for slot, j in enumerate(info["neighbour_index"]):
            if j >= 0:
                assert np.array_equal(info["neighbour_poses"][slot], measured[j])


def test_total_loss_delivers_nothing_and_the_age_grows():
    env, ages, obs, infos = _run({"comm_loss": 1.0}, steps=40)
    mask = np.array([infos[a]["neighbour_mask"] for a in env.possible_agents])
    assert np.array_equal(ages[-1][mask], np.full(mask.sum(), 40))
    assert np.all(ages[:, ~mask] == 0)  # padding
    # Nothing new arrived: every neighbour pose is still the reset's.
    start = env.start_poses
    for agent in env.possible_agents:
        info = infos[agent]
        for slot, j in enumerate(info["neighbour_index"]):
            if j >= 0:
                assert np.abs(info["neighbour_poses"][slot] - start[j]).max() < 0.1
                assert np.abs(env.measured_poses[j] - start[j]).max() > 0.5  # but it moved


@pytest.mark.parametrize(("layout", "size", "unit"), [("v1", 44, 1.0), ("v2", 45, 100.0)])
def test_observations_show_the_age_growing_when_asked_to(layout, size, unit):
    # v1 in steps, v2 in hundreds of steps (AGE_SCALE).
    env, _, obs, infos = _run({"comm_loss": 1.0, "obs_ages": True, "observation": layout}, 12)
    m = env.max_neighbours
    assert obs.shape[-1] == size + m
    ages = obs[:, :, -3 - m : -3] * unit  # before the three role entries
    mask = np.array([infos[a]["neighbour_mask"] for a in env.possible_agents])
    expected = np.tile(np.arange(1, 13)[:, None], (1, mask.sum())).astype(np.float32)
    np.testing.assert_allclose(ages[:, mask], expected, rtol=1e-6)
    assert np.all(ages[:, ~mask] == 0)
    for agent in env.possible_agents:
        assert env.observation_space(agent).contains(obs[-1, env.agent_name_mapping[agent]])


def test_a_delay_holds_messages_exactly_that_many_steps():
    env, ages, _, _ = _run({"comm_delay": 3}, steps=20)
    valid = ages[0] != 0
    assert np.all(ages[:3][:, valid] == np.arange(1, 4)[:, None])  # nothing before step 3
    assert np.all(ages[3:][:, valid] == 3)


def test_loss_rate_and_bursts_match_the_gilbert_elliott_parameters():
    rng = np.random.default_rng(0)
    loss = 0.3
    for burst in (1.0, 4.0):
        channel = Channel(200, 2, 0, loss, burst)
        owner = np.tile(np.arange(200)[:, None], (1, 2))
        channel.reset(owner, np.zeros((200, 3)), rng)
        lost = []
        for step in range(1, 2001):
            _, _, age = channel.step(step, np.zeros((200, 3)), np.zeros((200, 3)), rng)
            lost.append(age > 0)
        lost = np.array(lost)
        assert abs(lost.mean() - loss) < 0.02
        # mean length of a run of losses: burst / (1 - loss)
        runs = []
        for link in lost.reshape(len(lost), -1).T[:100]:
            edges = np.diff(np.concatenate(([0], link.astype(int), [0])))
            runs += list(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))
        assert abs(np.mean(runs) - burst / (1 - loss)) < 0.15 * burst / (1 - loss)


def test_the_channel_does_not_shift_the_noise_and_is_seeded_across_processes():
    _, _, clean, _ = _run({"noise": True})
    env, ages, lossy, _ = _run({"noise": True, "comm_loss": 0.5})
    assert ages.max() > 0
    # Own-pose entries (the commands and, for the leader, its target) come from the same
    # measurement stream with and without losses.
    leader = env.formation.leader
    assert np.array_equal(clean[:, leader, :6], lossy[:, leader, :6])
    options = json.dumps({"noise": True, "comm_loss": 0.4, "comm_delay": 2, "comm_burst": 3})
    digests = {
        subprocess.run(
            [sys.executable, "-c", TRACE, options], capture_output=True, text=True, check=True
        ).stdout
        for _ in range(2)
    }
    assert len(digests) == 1


@pytest.mark.parametrize(
    ("option", "value", "needed"),
    [
        ("comm_loss", 1.5, "probability"),
        ("comm_loss", -0.1, "probability"),
        ("comm_delay", -1, "int"),
        ("comm_delay", 2.5, "int"),
        ("comm_burst", 0.5, ">= 1"),
    ],
)
def test_channel_options_are_checked_at_construction(option, value, needed):
    with pytest.raises(ValueError, match=option) as error:
        vform_env.parallel_env("open", **{option: value})
    assert needed in str(error.value)
