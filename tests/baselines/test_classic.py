import numpy as np
import pytest

import vform_env
from baselines.classic import PotentialFieldConfig, PotentialFieldPolicy, RandomPolicy
from vform_eval.rollout import record_episode


def leader_infos(obstacles):
    """The leader's infos in the env's layout, ``obstacles`` in 4 padded slots."""
    reference = np.zeros((6, 3))
    reference[:, 0] = np.linspace(0.2, 0.7, 6)  # close: no command is clipped
    cells = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    padded = np.zeros((4, 2))
    padded[: len(cells)] = cells
    padded[len(cells) :] = [0.1, 0.0]  # padding right beside the robot: must not repel
    return {
        "robot_2": {
            "pose": np.zeros(3),
            "parent": np.int64(-1),
            "reference": reference,
            "reference_velocity": np.tile([0.5, 0.0, 0.0], (6, 1)),
            "obstacles": padded,
            "obstacle_mask": np.arange(4) < len(cells),
        }
    }


def test_obstacles_repel_and_far_ones_do_not():
    env = vform_env.parallel_env("open")
    policy = PotentialFieldPolicy(env)
    free = policy.act({}, leader_infos([]))["robot_2"]
    assert free[0] > 0 and abs(free[1]) < 1e-6
    left = policy.act({}, leader_infos([[0.5, 0.6]]))["robot_2"]  # ahead and to the left
    assert left[1] < -0.05 and left[0] < free[0]
    far = policy.act({}, leader_infos([[0.0, 3.5]]))["robot_2"]  # beyond influence_radius
    assert np.allclose(far, free)
    with pytest.raises(ValueError, match="position_gain"):
        PotentialFieldConfig(position_gain=-1.0)


def test_pf_tracks_the_open_scenario_and_random_is_reproducible():
    env = vform_env.parallel_env("open", max_steps=300)
    metrics = record_episode(env, PotentialFieldPolicy(env), seed=0).metrics()
    assert metrics["collisions"] == 0 and metrics["mean_pos_error"] < 0.5
    policy = RandomPolicy(env, seed=3)
    first = policy.act({}, {agent: {} for agent in env.possible_agents})
    policy.reset()
    again = policy.act({}, {agent: {} for agent in env.possible_agents})
    assert all(np.array_equal(first[a], again[a]) for a in first)
    assert all(env.action_space(a).contains(first[a]) for a in first)


def test_classical_policies_speak_only_the_rollout_protocol():
    env = vform_env.parallel_env("open")
    for policy in (PotentialFieldPolicy(env), RandomPolicy(env)):
        assert callable(policy.reset) and callable(policy.act)
        assert not hasattr(policy, "predict")  # no look-alike of SB3's predict
