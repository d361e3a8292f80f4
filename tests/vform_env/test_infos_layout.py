"""Infos any client can stack: numbers only, one shape and dtype per key, for every agent and
every step, masks that agree with their indices, and arrays a client may keep."""

from __future__ import annotations

import copy

import numpy as np
import pytest

import vform_env
from baselines.classic import PotentialFieldPolicy
from vform_env import vform_v1
from vform_env.infos import CONSTANT_KEYS, INFO_KEYS, REWARD_KEYS, STEP_KEYS, info_keys
from vform_env.rewards import REWARD_TERMS, TERM_NAMES

STEPS = 300
# Both versions: v1's layout (the paper reward's terms) and v2's (the learning reward's).
CASES = {
    "paper": {},
    "open-9": {"num_robots": 9},
    "paper-v2": {"version": 2},
    "open-9-v2": {"num_robots": 9, "version": 2},
}


def noisy_rollout(scenario: str, **overrides):
    """300 steps of the potential-field tracker plus random kicks, measurement noise on: the
    V flies its path (meeting the paper map's obstacles), its robots jostle (so the nearby
    lists change), and large kicks get clipped."""
    make = vform_env.parallel_env if overrides.pop("version", 1) == 2 else vform_v1.parallel_env
    env = make(scenario, noise=True, **overrides)
    assert env.noise
    policy = PotentialFieldPolicy(env)
    rng = np.random.default_rng(3)
    observations, infos = env.reset(seed=11)
    steps = [(infos, env.measured_poses, None)]
    for _ in range(STEPS):
        actions = {
            agent: action + rng.normal(0.0, 0.4, 3).astype(np.float32)
            for agent, action in policy.act(observations, infos).items()
        }
        observations, rewards, _, _, infos = env.step(actions)
        steps.append((infos, env.measured_poses, rewards))
    assert env.agents, "the episode ended early: the rollout would be shorter than 300 steps"
    return env, steps


@pytest.fixture(scope="module", params=list(CASES))
def rollout(request):
    name = request.param
    return name, *noisy_rollout(name.split("-")[0], **CASES[name])


def test_every_key_has_one_shape_and_dtype_for_every_agent_and_step(rollout):
    _, env, steps = rollout
    layout = env.info_layout
    assert tuple(layout) == info_keys(REWARD_TERMS[env.config.reward])
    if env.config.reward == "paper":
        assert tuple(layout) == INFO_KEYS
    for infos, _, _ in steps:
        assert list(infos) == env.possible_agents
        for agent, info in infos.items():
            assert tuple(info) == tuple(layout), agent
            for key, value in info.items():
                shape, dtype = layout[key]
                # Numbers only: numpy arrays or numpy scalars of a numeric or bool dtype.
                assert isinstance(value, np.ndarray | np.generic), (agent, key, type(value))
                assert value.dtype.kind in "biuf", (agent, key, value.dtype)
                assert value.shape == shape and value.dtype == dtype, (agent, key)


def test_every_key_stacks_over_agents_and_steps(rollout):
    _, env, steps = rollout
    n = len(env.possible_agents)
    for key, (shape, dtype) in env.info_layout.items():
        per_step = [np.stack([info[key] for info in infos.values()]) for infos, _, _ in steps]
        assert all(stacked.shape == (n, *shape) for stacked in per_step), key
        assert np.stack(per_step).shape == (len(steps), n, *shape)
        assert np.stack(per_step).dtype == dtype, key


def test_sizes_are_the_configured_maxima(rollout):
    name, env, steps = rollout
    n, cfg = len(env.possible_agents), env.config
    layout = env.info_layout
    assert layout["neighbour_index"][0] == (env.max_neighbours,)
    assert layout["nearby_index"][0] == (min(cfg.max_nearby, n - 1),) == (env.max_nearby,)
    assert layout["obstacles"][0] == (cfg.max_obstacles, 2)
    assert layout["reference"][0] == (cfg.reference_horizon + 1, 3)
    assert set(REWARD_KEYS) == {f"reward_{term}" for term in TERM_NAMES}


def test_indices_masks_and_poses_agree(rollout):
    name, env, steps = rollout
    f, cfg = env.formation, env.config
    seen = {"nearby": 0, "obstacles": 0, "clipped": 0}
    for infos, measured, _ in steps:
        for i, info in enumerate(infos.values()):
            assert info["agent_index"] == i and info["parent"] == f.parent[i]
            assert info["layer"] == f.layer[i]
            np.testing.assert_array_equal(info["pose"], measured[i])
            np.testing.assert_array_equal(info["formation_offset"], f.offsets[i])
            for what in ("neighbour", "nearby"):
                index, mask = info[f"{what}_index"], info[f"{what}_mask"]
                poses = info[f"{what}_poses"]
                np.testing.assert_array_equal(mask, index >= 0)
                assert mask.tolist() == sorted(mask.tolist(), reverse=True), "padding last"
                np.testing.assert_array_equal(poses[mask], measured[index[mask]])
                assert not poses[~mask].any() and i not in index[mask]
            if f.parent[i] >= 0:
                assert info["neighbour_index"][0] == f.parent[i]  # parent first
            near = info["nearby_index"][info["nearby_mask"]]
            gaps = np.hypot(*(measured[near, :2] - measured[i, :2]).T)
            assert (gaps <= cfg.sensing_radius).all() and (np.diff(gaps) >= 0).all()
            seen["nearby"] += len(near)
            cells, mask = info["obstacles"], info["obstacle_mask"]
            assert mask.tolist() == sorted(mask.tolist(), reverse=True), "padding last"
            assert not cells[~mask].any()
            reach = np.hypot(*(cells[mask] - measured[i, :2]).T)
            assert (reach <= cfg.obstacle_filter_radius).all() and (np.diff(reach) >= 0).all()
            assert env.grid.is_occupied(cells[mask]).all()
            seen["obstacles"] += int(mask.sum())
            seen["clipped"] += int(info["action_clipped"])
            assert info["action_clipped"] in (0, 1)
    # The rollout exercised what it checks: robots in range, clipped kicks, and on the
    # paper map obstacle cells (the open map has none).
    assert seen["nearby"] > 0 and seen["clipped"] > 0
    assert (seen["obstacles"] > 0) == name.startswith("paper")


def test_counters_and_reward_terms(rollout):
    _, env, steps = rollout
    terms_of = REWARD_TERMS[env.config.reward]
    weights = np.array([getattr(env.config, term) for term in terms_of])
    keys = [f"reward_{term}" for term in terms_of]
    totals = np.zeros(len(env.possible_agents), dtype=np.int64)
    clipped = np.zeros_like(totals)
    for step, (infos, _, rewards) in enumerate(steps):
        for i, (agent, info) in enumerate(infos.items()):
            assert info["time"] == step * env.config.dt
            totals[i] += info["collisions"]
            clipped[i] += info["action_clipped"]
            assert info["collisions_total"] == totals[i]
            assert info["clipped_actions"] == clipped[i]
            if rewards is not None:
                terms = np.array([info[key] for key in keys])
                assert rewards[agent] == pytest.approx(-(weights @ terms))


def test_infos_are_fresh_writable_arrays_a_client_may_keep():
    # The per-step keys: new at every step, writable, no memory shared with another
    # agent's or another step's.
    env = vform_env.parallel_env("paper", noise=True)
    _, first = env.reset(seed=0)
    kept = {key: value.copy() for key, value in first["robot_3"].items()}
    _, _, _, _, second = env.step(dict.fromkeys(env.possible_agents, np.full(3, 0.3)))
    for key, value in first["robot_3"].items():
        np.testing.assert_array_equal(value, kept[key])  # the step changed nothing kept
        if key in STEP_KEYS and isinstance(value, np.ndarray):
            assert value.flags.writeable, key
            assert not np.shares_memory(value, second["robot_3"][key]), key
            for other in second.values():
                assert not np.shares_memory(value, other[key]), key
    # Writing into one agent's infos touches neither another agent's nor the env.
    measured = env.measured_poses
    second["robot_3"]["pose"][:] = 99.0
    second["robot_3"]["obstacles"][:] = 99.0
    np.testing.assert_array_equal(env.measured_poses, measured)
    assert not (second["robot_2"]["pose"] == 99.0).any()
    _, _, _, _, third = env.step(dict.fromkeys(env.possible_agents, np.zeros(3)))
    assert not (third["robot_3"]["obstacles"] == 99.0).any()


def test_constant_infos_are_read_only_and_never_change():
    # The lineup's keys and the reference: handed out read-only, so nobody can write into
    # the env through them, and what a client keeps stays as it was, across a failure too.
    assert set(STEP_KEYS) | set(CONSTANT_KEYS) | {"reference", "reference_velocity", "time"} == set(
        INFO_KEYS
    )
    env = vform_env.parallel_env("open", noise=False, failures="robot_1@0.3:remove")
    _, first = env.reset(seed=0)
    reference = env.reference.sample(np.array([0.0]))[0]
    np.testing.assert_array_equal(first["robot_0"]["reference"][0], reference)
    kept = {a: {k: np.copy(v) for k, v in info.items()} for a, info in first.items()}
    for key in (*CONSTANT_KEYS, "reference", "reference_velocity"):
        value = first["robot_0"][key]
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable, key
            with pytest.raises(ValueError, match="read-only"):
                value[...] = 0
    assert isinstance(first["robot_0"]["time"], np.float64)
    parents = []
    for _ in range(10):
        _, _, _, _, infos = env.step({a: np.array([0.2, 0.0, 0.0]) for a in env.agents})
        parents.append(infos["robot_0"]["parent"])
    assert len(set(parents)) == 2  # robot_0 followed robot_1, which then left the V
    for agent, info in first.items():
        for key, value in info.items():
            np.testing.assert_array_equal(value, kept[agent][key])


def test_names_come_once_from_the_env():
    # Indices in infos name agents through env.possible_agents, fixed for the env's life.
    env = vform_env.parallel_env("open", num_robots=7, noise=False)
    _, infos = env.reset(seed=0)
    names = env.possible_agents
    for agent, info in infos.items():
        assert names[info["agent_index"]] == agent
        near = info["nearby_index"][info["nearby_mask"]]
        assert all(names[j] in infos for j in near)
    assert names[infos["robot_0"]["parent"]] == "robot_1"


def test_constant_infos_stay_read_only_in_a_copy_after_a_failure():
    # A failure's lineup has an info builder of its own; a deep copy of the env must not turn
    # its shared arrays writable (numpy's deepcopy would), or a write would reach every
    # later step's infos.
    env = vform_env.parallel_env("open", noise=False, failures="robot_1@0.3:remove")
    env.reset(seed=0)
    for _ in range(10):
        env.step({a: np.array([0.2, 0.0, 0.0]) for a in env.agents})
    clone = copy.deepcopy(env)
    for stepped in (env, clone):
        _, _, _, _, a = stepped.step({agent: np.zeros(3) for agent in stepped.agents})
        _, _, _, _, b = stepped.step({agent: np.zeros(3) for agent in stepped.agents})
        for key in ("offset", "formation_offset", "neighbour_index", "neighbour_mask"):
            assert not a["robot_2"][key].flags.writeable, key
            assert a["robot_2"][key] is b["robot_2"][key], key  # built once, shared
        # One reference view for every agent of a step, read-only.
        assert a["robot_0"]["reference"] is a["robot_2"]["reference"]
        assert not a["robot_0"]["reference"].flags.writeable
        np.testing.assert_array_equal(b["robot_0"]["reference"][1], a["robot_0"]["reference"][2])
