"""PettingZoo's own recipes on the env, with no wrapper of ours: ``max_cycles``, the state and
its space, finite observation bounds, and the registry (``pettingzoo.make``)."""

from __future__ import annotations

import importlib
import pickle
import subprocess
import sys
import warnings

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import max_cycles_test, parallel_api_test, state_test
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

import vform_env
from vform_env import VFormationEnv, vform_v1
from vform_env.registration import ENV_IDS


def random_rollout(env, steps: int, seed: int = 0, scale: float = 1.0):
    """Yields ``(observations, infos)`` after a reset and each of ``steps`` random steps
    (uniform over ``scale`` times the action box, so ``scale > 1`` also gets clipped)."""
    rng = np.random.default_rng(seed)
    high = env.action_space(env.possible_agents[0]).high
    observations, infos = env.reset(seed=seed)
    yield observations, infos
    for _ in range(steps):
        actions = {a: rng.uniform(-scale * high, scale * high) for a in env.agents}
        observations, _, _, _, infos = env.step(actions)
        yield observations, infos
        if not env.agents:
            return


# -- max_cycles ------------------------------------------------------------------------------
def test_pettingzoo_max_cycles_test():
    max_cycles_test(vform_v1)


def test_max_cycles_truncates_at_that_step():
    env = vform_env.parallel_env("open", max_cycles=7)
    assert env.max_steps == 7 and env.config.max_steps == 7
    env.reset(seed=0)
    zero = dict.fromkeys(env.possible_agents, np.zeros(3))
    for step in range(1, 8):
        _, _, terminations, truncations, _ = env.step(zero)
        assert all(truncations.values()) == (step == 7) and not any(terminations.values())
    assert env.agents == []
    # EzPickle rebuilds from the constructor arguments: the cap survives a pickle.
    assert pickle.loads(pickle.dumps(env)).max_steps == 7
    # The AEC forms take it too.
    assert vform_v1.env("open", max_cycles=3).unwrapped.max_steps == 3
    assert vform_v1.raw_env("open", max_cycles=3).unwrapped.max_steps == 3


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"max_cycles": 5, "max_steps": 6}, r"max_cycles=5 and max_steps=6 disagree"),
        ({"max_cycles": 0}, r"max_cycles must be .*\[1, 1000000\].*got 0"),
        ({"max_cycles": "5"}, r"max_cycles must be .*got '5'"),
        ({"max_cycles": 2.5}, r"max_cycles must be"),
        ({"max_cycles": True}, r"max_cycles must be"),
    ],
)
def test_bad_or_conflicting_max_cycles_fail_at_construction(options, message):
    with pytest.raises(ValueError, match=message):
        vform_env.parallel_env("open", **options)


def test_max_cycles_and_max_steps_may_agree():
    assert vform_env.parallel_env("open", max_cycles=9, max_steps=9).max_steps == 9
    assert vform_env.parallel_env("open", max_cycles=None).max_steps > 100  # the default


# -- state ---------------------------------------------------------------------------------
def test_pettingzoo_state_test():
    state_test(vform_v1.env("cluttered", max_steps=40), vform_v1.parallel_env("cluttered"), 20)


def test_state_is_true_poses_then_targets_with_wrapped_headings():
    env = vform_env.parallel_env("open", noise=False)
    n = len(env.possible_agents)
    env.reset(seed=0)
    turn = dict.fromkeys(env.possible_agents, np.array([0.0, 0.0, env.config.w_max]))
    for _ in range(100):  # 100 steps at w_max turn every robot by 7.9 rad: headings unwrap
        env.step(turn)
    assert (np.abs(env.true_poses[:, 2]) > np.pi).all()
    state = env.state()
    assert state.shape == env.state_space.shape == (6 * n,) and state.dtype == np.float32
    expected = np.concatenate((env.true_poses, env.targets))
    expected[:, 2] = (expected[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(state.reshape(2 * n, 3), expected, atol=1e-5)
    assert env.state_space.contains(state)


def test_state_and_observations_stay_in_their_spaces_when_robots_leave_the_map():
    # The map has no walls: driven straight up for 300 s, every robot ends far past the
    # arena's top edge. What is out of reach is clipped to the bounds.
    env = vform_env.parallel_env("open", noise=True, max_steps=4000)
    observations, _ = env.reset(seed=0)
    away = dict.fromkeys(env.possible_agents, np.array([0.0, 1.0, 0.0]))
    for _ in range(3000):
        observations, *_ = env.step(away)
    x0, x1, y0, y1 = env.arena
    assert (env.true_poses[:, 1] > y1 + 200).all()
    state = env.state().reshape(-1, 3)
    assert env.state_space.contains(env.state())
    assert (state[: len(env.possible_agents), 1] == np.float32(y1)).all()
    space = env.observation_space("robot_0")
    for observation in observations.values():
        assert space.contains(observation)
    # The leader's error to a reference still on the map is at its bound.
    leader = observations[env.possible_agents[env.formation.leader]]
    assert np.isclose(np.abs(leader[3:5]).max(), space.high[3])


# -- observation bounds ---------------------------------------------------------------------
def test_observation_bounds_are_finite_and_physical():
    env = vform_v1.parallel_env("paper")
    space = env.observation_space("robot_0")
    low, high = space.low, space.high
    assert np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()
    cfg, m, k = env.config, env.max_neighbours, env.config.obs_obstacles
    action = env.action_space("robot_0")
    np.testing.assert_array_equal(high[0:3], action.high)  # own command: the action box
    np.testing.assert_array_equal(low[0:3], action.low)
    assert high[5] == np.float32(np.pi) and low[5] == -np.float32(np.pi)
    assert high[6] == np.float32(np.sqrt(2) * cfg.v_max) and high[8] == np.float32(cfg.w_max)
    assert high[3] == high[9] == np.float32(cfg.obs_reach)  # error, neighbour position
    slots = np.arange(m) * 4 + 9
    assert (high[slots + 2] == np.float32(np.pi)).all() and (high[slots + 3] == 1).all()
    assert (low[slots + 3] == 0).all()
    cells = np.arange(k) * 3 + 9 + 4 * m
    assert (high[cells] == np.float32(cfg.obs_radius)).all() and (high[cells + 2] == 1).all()
    assert high[-3:].tolist() == [1, 1, 1] and low[-3:].tolist() == [0, -1, 0]
    # The state's positions: the arena (the map grown by the V's span plus its spacing).
    x0, x1, y0, y1 = env.arena
    xmin, xmax, ymin, ymax = env.grid.extent
    assert x0 < xmin and x1 > xmax and y0 < ymin and y1 > ymax
    assert env.state_space.high[:2].tolist() == [np.float32(x1), np.float32(y1)]


def test_one_observation_space_for_every_map():
    # A suite's sub-envs (different maps) must share one space: it is the config's alone.
    spaces = {
        name: vform_v1.parallel_env(name).observation_space("robot_0")
        for name in ("paper", "open", "corridor", "forest", "maze")
    }
    assert all(space == spaces["paper"] for space in spaces.values())
    wider = vform_v1.parallel_env("paper", obs_reach=30.0).observation_space("robot_0")
    assert wider.high[3] == 30.0 and wider != spaces["paper"]
    with pytest.raises(ValueError, match="obs_reach"):
        vform_v1.parallel_env("paper", obs_reach=0.0)


@pytest.mark.parametrize(("scenario", "overrides"), [("paper", {}), ("open", {"num_robots": 9})])
def test_observations_stay_in_the_space_over_a_noisy_random_rollout(scenario, overrides):
    env = vform_env.parallel_env(scenario, noise=True, **overrides)
    space = env.observation_space(env.possible_agents[0])
    for observations, _ in random_rollout(env, 300, scale=2.0):
        for agent, observation in observations.items():
            assert space.contains(observation), agent
        assert env.state_space.contains(env.state())


# -- registry --------------------------------------------------------------------------------
def test_registered_in_pettingzoo_on_import():
    code = (
        "import pettingzoo, vform_env\n"
        "for kind in ('parallel', 'aec'):\n"
        "    registry = getattr(pettingzoo, kind + '_registry')\n"
        "    assert 'vform/VFormation-v1' in registry, kind\n"
        "    assert 'vform/VFormation-v2' in registry, kind\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]


def test_pettingzoo_make_builds_both_forms():
    parallel = pettingzoo.make("parallel", "vform/VFormation-v1", scenario="open", max_cycles=5)
    assert type(parallel) is VFormationEnv and parallel.max_steps == 5
    assert parallel.metadata["name"] == "vform_v1"
    aec = pettingzoo.make("aec", "vform/VFormation-v1", scenario="open", max_cycles=5)
    assert type(aec) is OrderEnforcingWrapper and aec.unwrapped.max_steps == 5
    # v2 beside it, and the unversioned id the latest version.
    v2 = pettingzoo.make("parallel", "vform/VFormation-v2", scenario="open", max_cycles=5)
    assert v2.metadata["name"] == "vform_v2" and v2.config.reward == "learning"
    assert pettingzoo.spec("parallel", "vform/VFormation").id == "vform/VFormation-v2"
    assert set(ENV_IDS) == {"vform/VFormation-v1", "vform/VFormation-v2"}
    for version in ("v1", "v2"):
        parallel_api_test(
            pettingzoo.make(
                "parallel", f"vform/VFormation-{version}", scenario="cluttered", max_cycles=30
            ),
            num_cycles=30,
        )


def test_reimporting_registers_nothing_twice():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo warns when an id is overridden
        importlib.reload(vform_env.registration)
        vform_env.registration.register()
    assert pettingzoo.spec("aec", "vform/VFormation-v1").entry_point == "vform_env.vform_v1:env"
