"""Robot failures (issue 12, item 4): at its time a robot stops (an immovable obstacle) or
leaves the world, terminates alone, and the others re-form the V of N - 1 without a restart
of the DMPC."""

from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest

import vform_env
from controllers.policy import DMPCPolicy
from vform_model.formation import FormationSpec, reform
from vform_model.rules import formation_at_goal


def test_reform_keeps_the_order_and_replaces_a_lost_leader_by_the_lowest_layer():
    spec = FormationSpec()  # robots 0 1 [2] 3 4
    formation, members = reform(spec, [0, 2, 3, 4])  # a first-layer robot lost
    assert members.tolist() == [0, 2, 3, 4]
    assert members[formation.leader] == 2
    parents = {int(members[k]): int(members[p]) for k, p in enumerate(formation.parent) if p >= 0}
    assert parents == {0: 2, 3: 2, 4: 3}
    formation, members = reform(spec, [0, 1, 3, 4])  # the leader lost: robot_1 takes over
    assert members[formation.leader] == 1
    with pytest.raises(ValueError, match="at least two"):
        reform(spec, [4])


def _step_until(env, time_s, actions=None):
    observations, infos = env.reset(seed=0)
    out = None
    while env.time < time_s - 1e-9:
        out = env.step(actions(env) if actions else {a: np.zeros(3) for a in env.agents})
    return out


def test_a_failure_terminates_exactly_that_agent_and_the_v_re_forms():
    env = vform_env.parallel_env("open", noise=False, failures="robot_1@1.0:stop")
    observations, rewards, terminations, truncations, infos = _step_until(env, 1.0)
    assert env.steps == 10 and env.failed_at.tolist() == [-1, 10, -1, -1, -1]
    assert terminations == {a: a == "robot_1" for a in env.possible_agents}
    assert set(observations) == set(env.possible_agents)  # this step's agents: all five
    assert env.agents == ["robot_0", "robot_2", "robot_3", "robot_4"]
    assert int(infos["robot_0"]["parent"]) == 2 and int(infos["robot_0"]["layer"]) == 1
    assert int(infos["robot_3"]["parent"]) == 2
    # An action still sent for the failed robot is ignored; the next step has four agents.
    observations, rewards, terminations, truncations, infos = env.step(
        {a: np.zeros(3) for a in env.possible_agents}
    )
    assert set(observations) == set(rewards) == set(infos) == set(env.agents)
    layout = env.info_layout
    for agent in env.agents:
        for key, (shape, dtype) in layout.items():
            value = np.asarray(infos[agent][key])
            assert value.shape == shape and value.dtype == dtype, key


def test_a_stopped_robot_is_an_immovable_obstacle_a_removed_one_is_gone():
    def push_into_robot_1(env):
        # robot_0 drives at robot_1 (its parent, ahead and inwards), full speed.
        gap = env.true_poses[1, :2] - env.true_poses[0, :2]
        theta = env.true_poses[0, 2]
        c, s = np.cos(theta), np.sin(theta)
        body = np.array([c * gap[0] + s * gap[1], -s * gap[0] + c * gap[1]])
        command = np.append(body / np.abs(body).max(), 0.0)
        return {a: command if a == "robot_0" else np.zeros(3) for a in env.agents}

    for mode in ("stop", "remove"):
        env = vform_env.parallel_env("open", noise=False, failures=f"robot_1@0.1:{mode}")
        _step_until(env, 0.1)
        where = env.true_poses[1].copy()
        collisions = 0
        for _ in range(40):
            *_, infos = env.step(push_into_robot_1(env))
            collisions += int(infos["robot_0"]["collisions"])
        assert np.array_equal(env.true_poses[1], where)  # frozen: never pushed
        distance = np.hypot(*(env.true_poses[0, :2] - where[:2]))
        if mode == "stop":
            # Pressing at full speed sinks in by a fraction of a radius, as into a wall.
            assert collisions >= 1 and distance > 1.75 * env.config.robot_radius
            assert 1 in infos["robot_0"]["nearby_index"][infos["robot_0"]["nearby_mask"]]
        else:
            assert collisions == 0 and distance < 2 * env.config.robot_radius
            assert 1 not in infos["robot_0"]["nearby_index"][infos["robot_0"]["nearby_mask"]]


def test_a_copy_after_a_failure_steps_identically():
    env = vform_env.parallel_env("open", noise=True, failures="robot_3@0.5:stop,robot_0@1.0:remove")
    _step_until(env, 0.7)
    clone = copy.deepcopy(env)
    for _ in range(10):
        actions = {a: np.full(3, 0.3) for a in env.agents}
        a, b = env.step(actions), clone.step(actions)
        assert a[2] == b[2] and set(a[0]) == set(b[0])
        for agent in a[0]:
            assert np.array_equal(a[0][agent], b[0][agent])
    assert env.agents == clone.agents == ["robot_1", "robot_2", "robot_4"]


@pytest.mark.parametrize(
    ("failures", "message"),
    [
        ("robot_9@1:stop", "no robot_9"),
        ("robot_1@1:melt", "mode"),
        ("robot_1@-1:stop", "time"),
        ("robot_0@1:stop,robot_1@2:stop,robot_3@3:stop,robot_4@4:stop", "at least two"),
        (["robot_1@1:stop", "robot_1@2:remove"], "more than once"),
        ("robot_1@1:stop,", "an empty entry"),
        ("robot_1@1:stop,,robot_2@2:stop", "an empty entry"),
        ("robot_\u0661@1:stop", "must be 'robot_I@T:MODE'"),  # an Arabic-Indic digit
        ("robot_1@\u0661:stop", "must be 'robot_I@T:MODE'"),
        ("robot_1@1e999:stop", "time"),
    ],
)
def test_failures_are_checked_at_construction(failures, message):
    with pytest.raises(ValueError, match=message) as error:
        vform_env.parallel_env("open", failures=failures)
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("failure", ["robot_1@10:stop", "robot_2@10:remove"])
def test_after_a_first_layer_or_leader_failure_the_dmpc_brings_the_v_of_four_home(failure):
    env = vform_env.parallel_env("open", failures=failure)
    policy = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    policy.reset()
    collisions = 0
    while env.agents:
        observations, _, terminations, _, infos = env.step(policy.act(observations, infos))
        collisions += sum(int(info["collisions"]) for info in infos.values())
    assert collisions == 0
    lineup = env.lineup
    assert len(lineup.members) == 4 and len(policy.active) == 4
    # At the goal, by the termination rule, in the re-formed V's slots.
    members = lineup.members
    reference = env.reference
    assert formation_at_goal(
        env.true_poses[members],
        env.targets[members],
        env.time,
        lineup.formation.leader,
        reference.poses[-1, :2],
        reference.duration,
        env.config.goal_tolerance,
        env.config.slot_tolerance,
    )
    slots = lineup.formation.slot_poses(env.true_poses[lineup.leader])
    assert np.abs(env.true_poses[members, :2] - slots[:, :2]).max() < 2 * env.config.slot_tolerance


ALL_CONDITIONS = """
import hashlib, sys
import numpy as np
import vform_env
from vform_env import scenarios
scenario = scenarios.get_scenario("paper-crossing", 1)
env = vform_env.parallel_env(
    scenario, noise=True, sigma_pos=0.1, sensor_bias_pos=0.05, measurement_dropout=0.2,
    comm_loss=0.3, comm_delay=2, comm_burst=2.0, failures="robot_4@2.0:stop,robot_2@3.0:remove",
    obs_moving=2, obs_ages=True,
)
digest = hashlib.sha256()
observations, infos = env.reset(seed=5)
rng = np.random.default_rng(0)
while env.agents and env.steps < 60:
    observations, rewards, _, _, infos = env.step(
        {a: rng.uniform(-0.5, 0.5, 3) for a in env.agents}
    )
    for a in sorted(observations):
        digest.update(observations[a].tobytes())
        for key in ("neighbour_age", "neighbour_poses", "moving_position", "pose"):
            digest.update(np.ascontiguousarray(infos[a][key]).tobytes())
    digest.update(env.true_poses.tobytes())
print(digest.hexdigest(), env.failed_at.tolist())
"""


def test_every_condition_together_is_deterministic_for_a_seed_across_processes():
    runs = {
        subprocess.run(
            [sys.executable, "-c", ALL_CONDITIONS], capture_output=True, text=True, check=True
        ).stdout
        for _ in range(2)
    }
    assert len(runs) == 1
    assert "[-1, -1, 30, -1, 20]" in runs.pop()
