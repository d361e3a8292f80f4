"""VFormation-v2: the learning reward's bounded terms, the normalised observations, random
starts; and v1 left as it was beside it (the same dynamics under both)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import vform_env
from baselines.classic import PotentialFieldPolicy
from controllers.config import DMPCConfig
from controllers.policy import DMPCPolicy
from vform_env import vform_v1, vform_v2
from vform_env.infos import info_keys
from vform_env.observation import AGE_SCALE, OBS_SPAN
from vform_env.rewards import LEARNING_TERMS, learning_terms
from vform_model.geometry import world_to_body, wrap_to_pi


def _kick_rollout(env, steps: int, seed: int = 0, kick: float = 0.6, start: float | None = None):
    """The potential-field tracker plus random kicks: robots near walls and each other,
    from ``start`` [s] on the reference."""
    policy = PotentialFieldPolicy(env)
    rng = np.random.default_rng(seed)
    options = None if start is None else {"start_time": start}
    observations, infos = env.reset(seed=seed, options=options)
    yield observations, None, infos
    for _ in range(steps):
        if not env.agents:
            return
        actions = {
            a: np.asarray(u) + rng.normal(0.0, kick, 3).astype(np.float32)
            for a, u in policy.act(observations, infos).items()
        }
        observations, rewards, _, _, infos = env.step(actions)
        yield observations, rewards, infos


# -- versions --------------------------------------------------------------------------------
def test_v2_is_v1_with_the_learning_reward_and_observations():
    v1, v2 = vform_v1.parallel_env("paper"), vform_v2.parallel_env("paper")
    assert (v1.config.reward, v1.config.observation) == ("paper", "v1")
    assert (v2.config.reward, v2.config.observation) == ("learning", "v2")
    assert v1.metadata["name"] == "vform_v1" and v2.metadata["name"] == "vform_v2"
    assert tuple(v2.info_layout) == info_keys(LEARNING_TERMS)
    # Any option may still be given: v2's observations with the paper reward.
    mixed = vform_v2.parallel_env("paper", reward="paper")
    assert mixed.config.observation == "v2" and "reward_formation" in mixed.info_layout


def test_the_dmpc_flies_both_versions_bit_for_bit():
    # The reward and the observations are all v2 changes, and the DMPC reads neither.
    runs = []
    for make in (vform_v1.parallel_env, vform_v2.parallel_env):
        env = make("paper", max_steps=120)
        policy = DMPCPolicy.from_env(env, DMPCConfig())
        observations, infos = env.reset(seed=0)
        policy.reset()
        poses = []
        while env.agents:
            observations, _, _, _, infos = env.step(policy.act(observations, infos))
            poses.append(np.concatenate([env.true_poses, env.commands], axis=1))
        runs.append(np.array(poses))
    assert runs[0].shape == (120, 5, 6)
    assert np.array_equal(runs[0], runs[1])


# -- the learning reward -----------------------------------------------------------------
def test_the_reward_is_minus_the_weighted_named_terms():
    weights = {"tracking": 2.0, "heading": 0.3, "clearance": 1.5, "contact": 4.0}
    env = vform_env.parallel_env("paper", **weights)
    seen = dict.fromkeys(LEARNING_TERMS, 0.0)
    for _, rewards, infos in _kick_rollout(env, 200, kick=1.5):
        if rewards is None:
            continue
        for agent, info in infos.items():
            terms = np.array([info[f"reward_{t}"] for t in LEARNING_TERMS])
            assert ((terms >= 0) & (terms <= 1)).all(), (agent, terms)
            w = np.array([getattr(env.config, t) for t in LEARNING_TERMS])
            assert rewards[agent] == pytest.approx(-(w @ terms))
            for t, value in zip(LEARNING_TERMS, terms, strict=True):
                seen[t] = max(seen[t], value)
    assert all(seen[t] > 0 for t in ("tracking", "heading", "control")), seen


def test_the_terms_follow_their_documented_formulas():
    env = vform_env.parallel_env("paper", noise=False)
    cfg = env.config
    for _, rewards, infos in _kick_rollout(env, 80, kick=1.0):
        if rewards is None:
            continue
        poses, targets = env.true_poses, env.targets
        e = np.hypot(*(poses[:, :2] - targets[:, :2]).T)
        s = cfg.tracking_scale
        tracking = 0.7 * np.tanh(e / s) + 0.3 * np.tanh(e / (10 * s))
        heading = np.abs(wrap_to_pi(poses[:, 2] - targets[:, 2])) / np.pi
        bound = env.action_space("robot_0").high.astype(float)  # the box, in float32
        control = ((env.commands / bound) ** 2).sum(axis=1) / 3
        for i, agent in enumerate(env.possible_agents):
            info = infos[agent]
            assert info["reward_tracking"] == pytest.approx(tracking[i], rel=1e-12)
            assert info["reward_heading"] == pytest.approx(heading[i], rel=1e-12)
            assert info["reward_control"] == pytest.approx(control[i], rel=1e-12)
            assert info["reward_contact"] == float(info["collisions"] > 0)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=6, max_size=6),
    st.lists(st.floats(-50, 50), min_size=6, max_size=6),
    st.lists(st.floats(-3, 3), min_size=6, max_size=6),
    st.integers(0, 3),
    st.integers(0, 2),
    st.floats(1e-3, 10),
    st.floats(1e-3, 10),
)
def test_every_learning_term_is_bounded(xy, txy, commands, cells, contacts, scale, margin):
    # Anything at all: robots far off or on top of each other, in a cell, commands at the
    # box (clipped ones are the only ones the env applies): every term in [0, 1].
    n = 2
    poses = np.array([[xy[0], xy[1], xy[2]], [xy[3], xy[4], xy[5]]])
    targets = np.array([[txy[0], txy[1], txy[2]], [txy[3], txy[4], txy[5]]])
    grid = np.array([[[xy[0], xy[1]], [txy[0], txy[1]], [0.0, 0.0]]] * n)
    bound = np.array([1.0, 1.0, np.pi / 4])
    applied = np.clip(np.array(commands).reshape(n, 3), -bound, bound)
    out = np.full((n, len(LEARNING_TERMS)), np.nan)
    learning_terms(
        poses,
        targets,
        grid,
        np.full(n, cells),
        0.5,
        np.array([[[txy[3], txy[4]]]] * n),
        np.full((n, 1), 0.8),
        np.full((n, 1), contacts > 0),
        np.array([[1], [0]]),
        applied,
        bound,
        np.array([contacts, 0]),
        0.3,
        scale,
        margin,
        out,
    )
    assert np.isfinite(out).all() and (out >= 0).all() and (out <= 1).all()


# -- the v2 observations -------------------------------------------------------------------
def _sectors(pose, cells, half, robot_radius, obs_radius, count):
    """The free range per body-frame sector, brute force over the listed cells."""
    x, y, theta = pose
    free = np.full(count, obs_radius)
    for cx, cy in cells:
        gap = np.hypot(max(abs(x - cx) - half, 0), max(abs(y - cy) - half, 0)) - robot_radius
        bx, by = world_to_body(np.array([cx - x, cy - y]), theta)
        q = int((np.arctan2(by, bx) + np.pi) / (2 * np.pi / count)) % count
        free[q] = min(free[q], gap)
    return np.clip(free / obs_radius, 0, 1)


# Where the paper's robots meet their first obstacle cells; the warehouse's see racks at once.
@pytest.mark.parametrize(("scenario", "start"), [("paper", 24.0), ("warehouse", None)])
def test_v2_entries_are_normalised_as_documented(scenario, start):
    env = vform_env.parallel_env(scenario, noise=False)
    cfg, m = env.config, env.max_neighbours
    bound = np.array([cfg.v_max, cfg.v_max, cfg.w_max])
    unit = env.formation_spec.spacing
    space = env.observation_space("robot_0")
    sectors_seen = 0
    for observations, _, infos in _kick_rollout(env, 150, start=start):
        for i, agent in enumerate(env.possible_agents):
            obs, info = observations[agent], infos[agent]
            assert space.contains(obs), agent
            pose = info["pose"]
            np.testing.assert_allclose(obs[0:3], env.commands[i] / bound, atol=1e-6)
            if info["parent"] < 0:  # the leader: its target is the reference now
                target = info["reference"][0]
                error = world_to_body(target[:2] - pose[:2], pose[2]) / unit
                np.testing.assert_allclose(obs[3:5], np.clip(error, -OBS_SPAN, OBS_SPAN), atol=1e-5)
                assert obs[5] == pytest.approx(wrap_to_pi(target[2] - pose[2]) / np.pi, abs=1e-6)
            start = 9 + 4 * m
            cells = info["obstacles"][info["obstacle_mask"]]
            expected = _sectors(
                pose, cells, env.grid.resolution / 2, cfg.robot_radius, cfg.obs_radius, 16
            )
            np.testing.assert_allclose(obs[start : start + 16], expected, atol=1e-6)
            sectors_seen += int((expected < 1).sum())
            robots = obs[start + 16 : start + 16 + 9].reshape(3, 3)
            for k in range(3):
                j = info["nearby_index"][k] if k < len(info["nearby_index"]) else -1
                if j < 0:
                    assert robots[k].tolist() == [0, 0, 0]
                    continue
                offset = info["nearby_poses"][k, :2] - pose[:2]
                np.testing.assert_allclose(
                    robots[k, :2], world_to_body(offset, pose[2]) / cfg.sensing_radius, atol=1e-6
                )
                assert robots[k, 2] == 1
    assert sectors_seen > 0  # obstacles were in view


def test_one_v2_observation_space_for_every_map_and_scale():
    spaces = {
        name: vform_env.parallel_env(name).observation_space("robot_0")
        for name in ("paper", "open", "maze", "warehouse")
    }
    assert all(space == spaces["paper"] for space in spaces.values())
    assert spaces["paper"].shape == (9 + 4 * 2 + 16 + 9 + 3,)
    wider = vform_env.parallel_env("paper", obs_sectors=8, obs_robots=1, obs_moving=1)
    assert wider.observation_space("robot_0").shape == (9 + 8 + 8 + 3 + 6 + 3,)


def test_moving_discs_fill_the_sectors_and_their_own_slots():
    env = vform_env.parallel_env("forest-moving", noise=False, obs_moving=2)
    space = env.observation_space("robot_0")
    in_view = 0
    # From where the first disc comes into view, a little before.
    for observations, _, infos in _kick_rollout(env, 200, kick=0.2, start=30.0):
        for agent in env.possible_agents:
            obs, info = observations[agent], infos[agent]
            assert space.contains(obs)
            sensed = info["moving_mask"]
            if not sensed.any():
                continue
            in_view += 1
            start = 9 + 4 * env.max_neighbours
            slot = obs[start + 16 + 9 : start + 16 + 9 + 6]
            assert slot[5] == 1.0
            offset = info["moving_position"][0] - info["pose"][:2]
            np.testing.assert_allclose(
                slot[:2],
                np.clip(world_to_body(offset, info["pose"][2]) / env.config.sensing_radius, -4, 4),
                atol=1e-5,
            )
            gap = np.hypot(*offset) - info["moving_radius"][0] - env.config.robot_radius
            # The disc's sector is no freer than the disc is far.
            assert obs[start : start + 16].min() <= max(gap / env.config.obs_radius, 0) + 1e-6
    assert in_view > 0


def test_ages_are_in_hundreds_of_steps():
    env = vform_env.parallel_env("cluttered", comm_loss=1.0, obs_ages=True)
    space = env.observation_space("robot_0")
    assert space.high[-4] == 1.0 and space.low[-4] == np.float32(-1 / AGE_SCALE)


# -- starting state ------------------------------------------------------------------------
def test_random_starts_are_free_seeded_and_on_the_reference():
    env = vform_env.parallel_env("paper", random_start=1.0)
    rows = env.free_start_rows
    assert rows[0] == 0 and np.all(np.diff(rows) > 0) and not rows.flags.writeable
    assert len(rows) < np.ceil(env.reference.duration / env.config.dt)  # some are blocked
    starts = []
    for seed in range(6):
        env.reset(seed=seed)
        starts.append(env.time)
        row = round(env.time / env.config.dt)
        assert row in set(rows.tolist())
        np.testing.assert_allclose(
            env.true_poses, env.formation.slot_poses(env.reference.sample(env.time))
        )
        assert env.steps == 0
    assert len(set(starts)) == 6
    again = vform_env.parallel_env("paper", random_start=1.0)
    assert [again.reset(seed=s) and again.time for s in range(6)] == starts
    # The stream is the start's own: the noise of an episode is as without random starts.
    plain = vform_env.parallel_env("paper")
    a, _ = plain.reset(seed=3)
    b, _ = vform_env.parallel_env("paper", random_start=0.0).reset(seed=3)
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_an_episode_from_a_start_time_runs_on_from_there():
    env = vform_env.parallel_env("paper", max_steps=30)
    start = env.free_start_rows[len(env.free_start_rows) // 2] * env.config.dt
    _, infos = env.reset(seed=0, options={"start_time": start + 0.04})
    assert env.time == pytest.approx(start) and env.steps == 0
    np.testing.assert_allclose(infos["robot_2"]["reference"][0], env.reference.sample(start))
    for _ in range(30):
        _, _, _, truncations, infos = env.step(dict.fromkeys(env.agents, np.zeros(3)))
    assert all(truncations.values()) and env.time == pytest.approx(start + 3.0)
    # A start whose slots are blocked, or out of the reference, is refused in one line.
    blocked = set(range(len(env._reference_table))) - set(env.free_start_rows.tolist())
    row = min(k for k in blocked if k * env.config.dt < env.reference.duration)
    with pytest.raises(ValueError, match="obstacle"):
        env.reset(options={"start_time": row * env.config.dt})
    for bad in (-1.0, env.reference.duration, float("nan"), "10", True):
        with pytest.raises(ValueError, match="start_time"):
            env.reset(options={"start_time": bad})


@pytest.mark.parametrize(
    ("seed", "options", "match"),
    [
        (True, None, "seed"),
        (1.5, None, "seed"),
        ([1, 2], None, "seed"),
        (-1, None, "out of range"),
        (2**64, None, "out of range"),
        (0, "bogus", "dict"),
        (0, {"start": 3.0}, "unknown key 'start'"),
    ],
)
def test_reset_refuses_bad_seeds_and_unknown_options(seed, options, match):
    env = vform_env.parallel_env("open")
    with pytest.raises(ValueError, match=match):
        env.reset(seed=seed, options=options)
    env.reset(seed=np.int64(3), options={"options": 1})  # PettingZoo's api_test probe
