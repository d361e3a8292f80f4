"""copy.deepcopy(env) branches an episode; pickle and copy.copy rebuild from the constructor."""

import copy
import pickle

import numpy as np
import pytest

import vform_env
from vform_env.scenario import Scenario

K = 25  # steps before the copy, and steps compared after it


def wall_env(**overrides):
    """A V flying along a wall just above its left branch, so that contacts happen."""
    occupancy = np.zeros((30, 40), dtype=bool)
    occupancy[20, :] = True
    scenario = Scenario.from_waypoints(occupancy, np.array([[8.0, 15.0], [30.0, 15.0]]))
    return vform_env.parallel_env(scenario, **{"noise": True, **overrides})


def wall_actions(seed: int) -> np.ndarray:
    """``(2K, N, 3)`` seeded random commands: everybody drifts up into the wall, and
    robot_4 pushes into robot_3, so both kinds of contact are open at the copy."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, (2 * K, 5, 3)) + np.array([0.0, 0.9, 0.0])
    actions[:, 3] = rng.uniform(-0.1, 0.1, (2 * K, 3)) + np.array([0.0, 0.4, 0.0])
    actions[:, 4] = rng.uniform(-0.1, 0.1, (2 * K, 3)) + np.array([0.6, 1.0, 0.0])
    actions[::7, 0, 0] = 1e308  # huge commands are clipped, and counted, in both branches
    return actions


def state(env) -> dict:
    """What a step reads or writes, beyond what it returns."""
    return {
        "poses": env.true_poses,
        "velocities": env.world.velocities,
        "touching": env.world.touching,
        "measured": env.measured_poses,
        "targets": env.targets,
        "commands": env.commands,
        "collisions": env.collisions_total.copy(),
        "clipped": env.clipped_total.copy(),
        "steps": env.steps,
        "time": env.time,
        "agents": list(env.agents),
        "rng": env._rng.bit_generator.state,
    }


def assert_same(a, b, where: str = "") -> None:
    """Bit-identical, recursively through dicts, lists and tuples."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, where
        assert np.array_equal(a, b), where
    elif isinstance(a, list | tuple) and not isinstance(a, str):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def run(env, actions: np.ndarray) -> list:
    """Every step's outputs plus the state after it."""
    trace = []
    for command in actions:
        outputs = env.step(dict(zip(env.possible_agents, command, strict=True)))
        trace.append((outputs, state(env)))
    return trace


def test_deepcopy_mid_episode_branches_bit_identically():
    env = wall_env()
    actions = wall_actions(seed=5)
    env.reset(seed=11)
    run(env, actions[:K])
    # The hard case: contacts are open (pymunk holds bias velocities and cached impulses).
    assert env.world.touching.sum() >= 2 and env.collisions_total.sum() >= 2
    clone = copy.deepcopy(env)
    assert_same(state(env), state(clone), "at the copy")
    before = state(env)
    branch = run(clone, actions[K:])
    assert_same(before, state(env), "original after stepping the copy")  # untouched
    original = run(env, actions[K:])
    assert_same(original, branch, "trace")
    # The compared steps did include new collisions and clipped actions.
    assert env.collisions_total.sum() > before["collisions"].sum()
    assert env.clipped_total.sum() > before["clipped"].sum()


def test_stepping_the_original_leaves_the_copy_alone():
    env = wall_env()
    actions = wall_actions(seed=6)
    env.reset(seed=3)
    run(env, actions[:K])
    clone = copy.deepcopy(env)
    at_copy = state(clone)
    run(env, actions[K:])
    assert_same(at_copy, state(clone), "copy after stepping the original")


def test_a_copy_owns_every_writable_array():
    env = wall_env()
    env.reset(seed=0)
    run(env, wall_actions(seed=0)[:3])
    clone = copy.deepcopy(env)
    for owner, twin in ((env, clone), (env.world, clone.world)):
        for name, value in vars(owner).items():
            if isinstance(value, np.ndarray) and value.flags.writeable:
                assert not np.shares_memory(value, getattr(twin, name)), name
    assert clone.world is not env.world and clone.world.space is not env.world.space
    assert clone._rng is not env._rng
    # Immutable parts are shared rather than rebuilt.
    assert clone.grid is env.grid and clone.scenario is env.scenario


def test_deepcopy_before_reset_and_after_the_episode():
    fresh = vform_env.parallel_env("cluttered", max_steps=3)
    unreset = copy.deepcopy(fresh)
    assert unreset.agents == [] and unreset.world is None
    a, _ = fresh.reset(seed=4)
    b, _ = unreset.reset(seed=4)
    assert_same(a, b)
    zero = dict.fromkeys(fresh.possible_agents, np.zeros(3))
    for _ in range(3):
        fresh.step(zero)
    finished = copy.deepcopy(fresh)
    assert finished.agents == [] and finished.steps == 3
    with pytest.raises(RuntimeError, match="reset"):
        finished.step(zero)
    assert_same(finished.reset(seed=1), fresh.reset(seed=1))


def test_deepcopy_of_a_rendering_env_draws_the_same_frame():
    env = vform_env.parallel_env("cluttered", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(dict.fromkeys(env.possible_agents, np.array([0.5, 0.1, 0.2])))
    frame = env.render()
    clone = copy.deepcopy(env)
    assert clone._renderer is None  # its own, on first use
    assert np.array_equal(clone.render(), frame)


@pytest.mark.parametrize(
    "rebuild", [lambda env: pickle.loads(pickle.dumps(env)), copy.copy], ids=["pickle", "copy"]
)
def test_pickle_and_shallow_copy_rebuild_an_unreset_env_from_the_constructor(rebuild):
    env = wall_env(num_robots=5, formation=3.0)
    env.reset(seed=8)
    run(env, wall_actions(seed=1)[:K])
    clone = rebuild(env)
    assert clone.config == env.config and clone.grid == env.grid
    assert clone.possible_agents == env.possible_agents and clone.noise == env.noise
    assert clone.agents == [] and clone.world is None  # EzPickle: constructor arguments only
    with pytest.raises(RuntimeError, match="reset"):
        clone.step(dict.fromkeys(clone.possible_agents, np.zeros(3)))
    # After a reset it is the env the arguments describe: the same seed replays the episode.
    reference = wall_env(num_robots=5, formation=3.0)
    assert_same(clone.reset(seed=8), reference.reset(seed=8))
    actions = wall_actions(seed=1)[:K]
    assert_same(run(clone, actions), run(reference, actions))
