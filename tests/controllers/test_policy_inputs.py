"""DMPCPolicy refuses malformed ``infos`` with an error naming the robot, before solving."""

from __future__ import annotations

import copy

import numpy as np
import pytest

import vform_env
from controllers.dmpc import MessageBus, shift_horizon
from controllers.local import solve_local
from controllers.policy import DMPCPolicy
from vform_model.formation import FormationSpec

AGENT = "robot_3"  # a follower
LEADER = "robot_2"


@pytest.fixture(scope="module")
def env_infos():
    env = vform_env.parallel_env("paper")
    observations, infos = env.reset(seed=0)
    # At the paper's start the robots sense each other but no obstacle: give robot_3 three
    # valid cells within r_safe, so the obstacle cases below have something to corrupt.
    assert infos[AGENT]["nearby_mask"].any() and not infos[AGENT]["obstacle_mask"].any()
    infos = {agent: dict(info) for agent, info in infos.items()}
    cells = np.zeros_like(infos[AGENT]["obstacles"])
    cells[:3] = infos[AGENT]["pose"][:2] + np.array([[3.5, 0], [0, 3.5], [-4, 0]])
    infos[AGENT]["obstacles"] = cells
    infos[AGENT]["obstacle_mask"] = np.arange(len(cells)) < 3
    return env, observations, infos


def counting_policy(env):
    calls = []

    def solver(problem, config, warm):
        calls.append(1)
        return solve_local(problem, config, warm)

    return DMPCPolicy.from_env(env, solver=solver), calls


def fresh(infos):
    """A copy of ``infos`` whose entries a case may replace (arrays stay the env's)."""
    return {agent: dict(info) for agent, info in infos.items()}


def set_entry(agent, key, value):
    def corrupt(infos, H):
        infos[agent][key] = value(infos[agent][key], H) if callable(value) else value

    return corrupt


def with_cell(value, row=1):
    def cells(old, H):
        new = np.array(old, dtype=float)
        new[row, 0] = value
        return new

    return cells


def with_flag(slot, value, dtype=None):
    def flags(old, H):
        new = np.array(old, dtype=dtype)
        new[slot] = value
        return new

    return flags


def v0_nearby(infos, H):
    """The old layout: names, no indices."""
    del infos[AGENT]["nearby_index"], infos[AGENT]["nearby_mask"]
    infos[AGENT]["nearby"] = ("robot_1",)


def drop_agent(infos, H):
    del infos[AGENT]


def extra_agent(infos, H):
    infos["robot_5"] = copy.deepcopy(infos["robot_4"])


def not_a_dict(infos, H):
    infos[AGENT] = 3


def drop_key(key):
    def corrupt(infos, H):
        del infos[AGENT][key]

    return corrupt


# (case id, corruption, what the message must name besides the agent)
BAD_INPUTS = [
    ("obstacle-nan", set_entry(AGENT, "obstacles", with_cell(np.nan)), "obstacles"),
    ("obstacle-inf", set_entry(AGENT, "obstacles", with_cell(np.inf)), "obstacles"),
    ("obstacle-minus-inf", set_entry(AGENT, "obstacles", with_cell(-np.inf)), "obstacles"),
    ("obstacles-3-columns", set_entry(AGENT, "obstacles", np.zeros((4, 3))), r"\(4, 3\)"),
    ("obstacles-flat", set_entry(AGENT, "obstacles", np.zeros(8)), r"\(8,\)"),
    ("obstacles-3d", set_entry(AGENT, "obstacles", np.zeros((2, 2, 2))), r"\(2, 2, 2\)"),
    ("obstacles-text", set_entry(AGENT, "obstacles", [["a", "b"]]), "obstacles"),
    ("obstacles-unpadded", set_entry(AGENT, "obstacles", np.zeros((3, 2))), r"mask.*\(3,\)"),
    ("obstacle-mask-short", set_entry(AGENT, "obstacle_mask", np.ones(5, bool)), r"\(5,\)"),
    (
        "obstacle-mask-half",
        set_entry(AGENT, "obstacle_mask", with_flag(0, 0.5, float)),
        "mask.*0.5",
    ),
    ("obstacle-mask-text", set_entry(AGENT, "obstacle_mask", ["yes"] * 60), "obstacle_mask"),
    ("obstacle-mask-none", set_entry(AGENT, "obstacle_mask", None), "obstacle_mask"),
    ("pose-2", set_entry(AGENT, "pose", np.zeros(2)), r"pose.*\(2,\)"),
    ("pose-4", set_entry(AGENT, "pose", np.zeros(4)), r"pose.*\(4,\)"),
    ("pose-column", set_entry(AGENT, "pose", np.zeros((3, 1))), r"pose.*\(3, 1\)"),
    ("pose-scalar", set_entry(AGENT, "pose", 1.0), r"pose.*\(\)"),
    ("pose-none", set_entry(AGENT, "pose", None), "pose"),
    ("pose-nan", set_entry(AGENT, "pose", np.array([1.0, np.nan, 0.0])), "pose.*not finite"),
    ("pose-inf", set_entry(AGENT, "pose", np.array([np.inf, 1.0, 0.0])), "pose.*not finite"),
    ("pose-text", set_entry(AGENT, "pose", ["x", "y", "z"]), "pose"),
    ("nearby-unknown", set_entry(AGENT, "nearby_index", with_flag(0, 9)), "nearby_index.*9"),
    ("nearby-negative", set_entry(AGENT, "nearby_index", with_flag(0, -5)), "nearby.*-5"),
    ("nearby-itself", set_entry(AGENT, "nearby_index", with_flag(0, 3)), "nearby.*itself"),
    ("nearby-a-string", set_entry(AGENT, "nearby_index", "robot_1"), "nearby_index.*str"),
    ("nearby-names", set_entry(AGENT, "nearby_index", ("robot_1",)), "nearby_index.*tuple"),
    ("nearby-floats", set_entry(AGENT, "nearby_index", [1.0, 4.0]), "nearby_index.*float"),
    ("nearby-none", set_entry(AGENT, "nearby_index", None), "nearby_index"),
    ("nearby-mask-short", set_entry(AGENT, "nearby_mask", np.ones(2, bool)), r"\(4,\)"),
    ("nearby-mask-on-padding", set_entry(AGENT, "nearby_mask", np.ones(4, bool)), "padding"),
    ("nearby-v0-names", v0_nearby, "nearby.*v0 layout"),
    ("nearby-mask-alone", drop_key("nearby_index"), "nearby_mask.*no 'nearby_index'"),
    ("missing-agent", drop_agent, "lack"),
    ("unknown-agent", extra_agent, "robot_5"),
    ("info-not-a-dict", not_a_dict, "dict"),
    ("no-pose", drop_key("pose"), "'pose'"),
    ("no-obstacles", drop_key("obstacles"), "'obstacles'"),
    ("no-obstacle-mask", drop_key("obstacle_mask"), "'obstacle_mask'"),
]
BAD_REFERENCE = [  # the leader's reference: the message names the leader
    ("reference-nan", lambda ref, H: np.where(np.arange(len(ref))[:, None] == 2, np.nan, ref)),
    ("reference-short", lambda ref, H: np.asarray(ref)[:H]),
    ("reference-2-columns", lambda ref, H: np.asarray(ref)[:, :2]),
    ("reference-flat", lambda ref, H: np.asarray(ref).ravel()),
]


@pytest.mark.parametrize(("case", "corrupt", "names"), BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_infos_are_refused_naming_the_robot_before_solving(env_infos, case, corrupt, names):
    env, observations, infos = env_infos
    policy, calls = counting_policy(env)
    bad = fresh(infos)
    corrupt(bad, policy.team.config.horizon)
    agent = "robot_5" if case == "unknown-agent" else AGENT
    with pytest.raises(ValueError, match=names) as error:
        policy.act(observations, bad)
    assert agent in str(error.value)
    assert "\n" not in str(error.value)
    assert not calls, "the policy solved before refusing its input"
    assert policy.stats.steps == 0 and policy.last_report is None


@pytest.mark.parametrize(("case", "corrupt"), BAD_REFERENCE, ids=[c[0] for c in BAD_REFERENCE])
def test_a_bad_reference_is_refused_naming_the_leader(env_infos, case, corrupt):
    env, observations, infos = env_infos
    policy, calls = counting_policy(env)
    bad = fresh(infos)
    bad[LEADER]["reference"] = corrupt(bad[LEADER]["reference"], policy.team.config.horizon)
    with pytest.raises(ValueError, match=f"{LEADER}.*reference"):
        policy.act(observations, bad)
    assert not calls


def test_good_infos_still_drive_the_team(env_infos):
    # The control for the cases above: the uncorrupted copy is accepted, and huge but finite
    # cells (whose sum overflows a float) are far away, not "non-finite".
    env, observations, infos = env_infos
    policy, calls = counting_policy(env)
    actions = policy.act(observations, fresh(infos))
    assert set(actions) == set(env.possible_agents) and len(calls) == 5
    far = fresh(infos)
    far[AGENT]["obstacles"] = np.array([[1e308, 1e308], [1e308, -1e308]])
    far[AGENT]["obstacle_mask"] = np.array([True, True])
    with np.errstate(over="ignore"):
        policy.act(observations, far)
    # Padding is not read: whatever it holds, under a False mask, is no cell. Masks may be
    # 0 / 1 numbers and indices any integers; without nearby entries nobody is nearby.
    other = fresh(infos)
    other[AGENT]["obstacles"] = with_cell(np.nan, row=10)(other[AGENT]["obstacles"], 0)
    other[AGENT]["obstacle_mask"] = other[AGENT]["obstacle_mask"].astype(np.float32)
    other[AGENT]["nearby_index"] = other[AGENT]["nearby_index"].astype(np.int32).tolist()
    other[AGENT]["nearby_mask"] = other[AGENT]["nearby_mask"].astype(int)
    del other["robot_0"]["nearby_index"], other["robot_0"]["nearby_mask"]
    policy.act(observations, other)
    assert policy.stats.steps == 3


def test_an_env_with_more_robots_than_the_policy_was_built_for_is_refused():
    policy = DMPCPolicy.from_env(vform_env.parallel_env("open"), warm=False)
    larger = vform_env.parallel_env("open", num_robots=7)
    observations, infos = larger.reset(seed=0)
    with pytest.raises(ValueError, match=r"robot_5.*robot_6.*built for") as error:
        policy.act(observations, infos)
    assert "5 robots" in str(error.value)
    with pytest.raises(ValueError, match="distinct"):
        DMPCPolicy(["a", "a", "b", "c", "d"], policy.team)


def test_a_prediction_from_long_ago_is_shifted_at_most_a_horizon():
    formation = FormationSpec(5).build()
    bus = MessageBus(formation, "in")
    states = np.arange(18, dtype=float).reshape(6, 3)
    bus.publish(2, step=0, states=states)
    held = bus.receive(1, 2, step=10**9)  # a billion shifts, were they not capped
    np.testing.assert_array_equal(held, np.tile(states[-1], (6, 1)))
    once = shift_horizon(states)
    np.testing.assert_array_equal(bus.receive(1, 2, step=1), once)
