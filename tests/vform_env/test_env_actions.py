"""What env.step accepts as an action, what it clips, and what it refuses (and that a refusal
changes nothing)."""

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

import vform_env

AGENT = "robot_3"  # the agent whose action each case changes


@pytest.fixture(scope="module")
def env():
    return vform_env.parallel_env("cluttered", noise=True)


def snapshot(env) -> dict:
    """Everything a step would change."""
    return {
        "poses": env.true_poses,
        "velocities": env.world.velocities,
        "commands": env.commands,
        "measured": env.measured_poses,
        "steps": env.steps,
        "time": env.time,
        "collisions": env.collisions_total.copy(),
        "clipped": env.clipped_total.copy(),
        "rng": env._rng.bit_generator.state,
        "replay": env.world.replay_steps,
    }


def assert_unchanged(before: dict, after: dict) -> None:
    assert before.keys() == after.keys()
    for key, value in before.items():
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, after[key]), key
        else:
            assert value == after[key], key


def zero_actions(env) -> dict:
    return dict.fromkeys(env.possible_agents, np.zeros(3))


def low_high(env) -> tuple[np.ndarray, np.ndarray]:
    space = env.action_space(AGENT)
    return space.low.astype(float), space.high.astype(float)


@pytest.mark.parametrize(
    "action",
    [
        np.array([1e308, -1e308, 1e308]),
        [1e308, -1e308, 1e308],
        np.array([np.finfo(float).max, -np.finfo(float).max, np.finfo(float).max]),
        np.array([1e300, 1e300, -1e300], dtype=np.float64),
        (2**70, -(2**70), 2**70),  # ints beyond int64 but within float range
        np.array([np.iinfo(np.int64).max, np.iinfo(np.int64).min, 7]),
        np.array([np.finfo(np.float32).max, -np.finfo(np.float32).max, 9], dtype=np.float32),
    ],
    ids=[
        "1e308-array",
        "1e308-list",
        "float-max",
        "1e300",
        "int-2**70",
        "int64-extremes",
        "f32-max",
    ],
)
def test_huge_finite_actions_are_clipped_and_counted(env, action):
    env.reset(seed=0)
    actions = zero_actions(env)
    actions[AGENT] = action
    _, rewards, _, _, infos = env.step(actions)
    low, high = low_high(env)
    expected = np.clip(np.array([float(x) for x in np.asarray(action, dtype=object)]), low, high)
    assert np.array_equal(env.commands[3], expected)
    assert np.all(np.abs(env.commands[3]) == high)  # every component saturated
    assert infos[AGENT]["action_clipped"] and infos[AGENT]["clipped_actions"] == 1
    assert np.isfinite(rewards[AGENT])
    assert np.all(np.isfinite(env.true_poses))


@pytest.mark.parametrize(
    ("action", "expected"),
    [
        (np.array([0.5, -0.25, 0.125]), [0.5, -0.25, 0.125]),
        (np.array([0.5, -0.25, 0.125], dtype=np.float32), [0.5, -0.25, 0.125]),
        (np.array([0.5, -0.25, 0.125], dtype=np.float16), [0.5, -0.25, 0.125]),
        (np.array([1, 0, -1], dtype=np.int64), [1.0, 0.0, -1.0]),
        (np.array([1, 0, 0], dtype=np.uint8), [1.0, 0.0, 0.0]),
        ([0.5, -0.25, 0.125], [0.5, -0.25, 0.125]),
        ((0.5, -0.25, 0.125), [0.5, -0.25, 0.125]),
        ([1, 0, 0], [1.0, 0.0, 0.0]),
        ([np.float32(0.5), np.int8(-1), np.float64(0.125)], [0.5, -1.0, 0.125]),
        ([Fraction(1, 2), 0, 0], [0.5, 0.0, 0.0]),
        (np.array([5e-324, -5e-324, 0.0]), [5e-324, -5e-324, 0.0]),  # subnormals pass as is
    ],
    ids=[
        "f64",
        "f32",
        "f16",
        "int64",
        "uint8",
        "list",
        "tuple",
        "int-list",
        "numpy-scalars",
        "fraction",
        "subnormal",
    ],
)
def test_numeric_arrays_and_sequences_are_accepted(env, action, expected):
    env.reset(seed=0)
    actions = zero_actions(env)
    actions[AGENT] = action
    env.step(actions)
    low, high = low_high(env)
    assert np.array_equal(env.commands[3], np.clip(np.array(expected, dtype=float), low, high))


BAD_ACTIONS = [
    (10**400, "action is not numeric"),  # a lone int too big for a float: not even an array
    ([10**400, 0, 0], r"action element 0 \(1000.*\) is too large for a float"),
    ((0, -(10**400), 0), "action element 1 .* is too large for a float"),
    (
        np.array([np.longdouble("1e400"), 0, 0], dtype=np.longdouble),
        r"action \[1.e\+400, 0.*\] is too large for a float",
    ),
    ([np.longdouble("1e400"), 0, 0], "action element 0 .* too large for a float"),
    ("fast", "action is not numeric: got str 'fast'"),
    (["1", "2", "3"], "action is not numeric: element 0 is str '1'"),
    (np.array(["1", "2", "3"]), "action is not numeric: got an array of dtype <U1"),
    (b"\x00\x00\x00", "action is not numeric: got bytes"),
    ([b"1", 0, 0], "action is not numeric: element 0 is bytes"),
    (True, "action is not numeric: got bool"),
    (np.True_, "action is not numeric: got bool"),
    ([True, False, True], "action is not numeric: element 0 is bool True"),
    ([0.5, np.True_, 0.0], "action is not numeric: element 1 is bool"),
    (np.array([True, False, True]), "action is not numeric: got an array of dtype bool"),
    (1 + 2j, "action is not numeric: got complex"),
    ([0.0, 1j, 0.0], "action is not numeric: element 1 is complex"),
    (np.array([1 + 2j, 0, 0]), "action is not numeric: got an array of dtype complex128"),
    (np.ma.array([1.0, 2.0, 3.0], mask=[0, 1, 0]), "action is a masked array"),
    (np.ma.array([0.1, 0.2, 0.3]), "action is a masked array"),  # even with nothing masked
    (
        np.array([0.1, 0.2, 0.3], dtype=object),
        "action is not numeric: got an array of dtype object",
    ),
    (
        np.array([10**400, 0, 0], dtype=object),
        "action is not numeric: got an array of dtype object",
    ),
    (None, "action is not numeric: got NoneType None"),
    ([None, 0.0, 0.0], "action is not numeric: element 0 is NoneType"),
    ({"vx": 1.0}, "action is not numeric: got dict"),
    (
        np.array(["2020-01-01"] * 3, dtype="datetime64[D]"),
        "action is not numeric: got an array of dtype datetime64",
    ),
    ([[0.1, 0.2, 0.3]], r"action must have shape \(3,\), got \(1, 3\)"),
    ([[0.1, 0.2], [0.3]], r"action must have shape \(3,\), got a ragged nested sequence"),
    ([[0.1, 0.2], 0.3, 0.4], r"action must have shape \(3,\), got a ragged nested sequence"),
    ([0.1, 0.2], r"action must have shape \(3,\), got \(2,\)"),
    ([0.1, 0.2, 0.3, 0.4], r"action must have shape \(3,\), got \(4,\)"),
    (np.zeros((1, 3)), r"action must have shape \(3,\), got \(1, 3\)"),
    (0.5, r"action must have shape \(3,\), got \(\)"),
    (np.array([np.nan, 0.0, 0.0]), r"action contains NaN or inf: \[nan, 0.0, 0.0\]"),
    ([0.0, float("-inf"), 0.0], "action contains NaN or inf"),
    (np.array([0.0, 0.0, np.inf], dtype=np.float32), "action contains NaN or inf"),
]


@pytest.mark.parametrize(("action", "message"), BAD_ACTIONS)
def test_bad_actions_name_the_agent_and_change_nothing(env, action, message):
    env.reset(seed=0)
    env.step(zero_actions(env))  # mid-episode, with a non-trivial state to preserve
    before = snapshot(env)
    actions = zero_actions(env)
    actions[AGENT] = action
    with pytest.raises(ValueError, match=f"^{AGENT}: {message}") as caught:
        env.step(actions)
    assert "\n" not in str(caught.value)
    assert len(str(caught.value)) < 300  # 10**400 is summarised, not printed in full
    assert_unchanged(before, snapshot(env))


def test_the_first_bad_agent_in_order_is_named(env):
    env.reset(seed=0)
    actions = zero_actions(env)
    actions["robot_4"] = "fast"
    actions["robot_1"] = [np.nan, 0, 0]
    with pytest.raises(ValueError, match=r"^robot_1: action contains NaN"):
        env.step(actions)


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        ([np.zeros(3)] * 5, "actions must be a dict"),
        ({5: np.zeros(3)}, r"unknown agent\(s\) \[5\]; missing action\(s\) for \['robot_0'"),
        (
            {**{f"robot_{i}": np.zeros(3) for i in range(5)}, 5: 0, "robot_x": 0},
            r"unknown agent\(s\) \[5, 'robot_x'\] \(agents: ",  # mixed key types sort too
        ),
    ],
)
def test_bad_action_containers(env, actions, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(actions)


# -- property: finite -> clipped, anything non-finite -> refused, nothing moved -----------------
EDGES = [1e308, -1e308, 5e-324, -5e-324, 2.2250738585072014e-308, np.finfo(float).max, 0.0, -0.0]
FINITE = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True),
    st.sampled_from(EDGES),
    st.floats(-2.0, 2.0),  # inside and just outside the box
)
ANY = st.one_of(FINITE, st.floats(), st.sampled_from([np.inf, -np.inf, np.nan]))


def actions_of(component: st.SearchStrategy) -> st.SearchStrategy:
    """Five agents' actions, each three components packed as an array, a list or a tuple."""
    action = st.tuples(
        st.lists(component, min_size=3, max_size=3), st.sampled_from(["array", "list", "tuple"])
    )
    return st.lists(action, min_size=5, max_size=5)


@settings(max_examples=60, deadline=None)
@given(st.one_of(actions_of(FINITE), actions_of(ANY)))
def test_any_float_action_is_clipped_or_refused(env, drawn):
    env.reset(seed=0)
    pack = {"array": np.array, "list": list, "tuple": tuple}
    actions = {
        agent: pack[kind](values)
        for agent, (values, kind) in zip(env.possible_agents, drawn, strict=True)
    }
    raw = np.array([values for values, _ in drawn], dtype=float)
    finite = np.isfinite(raw).all(axis=1)
    before = snapshot(env)
    event("all finite" if finite.all() else "some non-finite")
    if finite.all():
        env.step(actions)
        low, high = low_high(env)
        assert np.array_equal(env.commands, np.clip(raw, low, high))
        assert env.steps == 1
    else:
        first_bad = env.possible_agents[int(np.flatnonzero(~finite)[0])]
        with pytest.raises(ValueError, match=f"^{first_bad}: action contains NaN or inf"):
            env.step(actions)
        assert_unchanged(before, snapshot(env))
