import numpy as np
import pytest

from vform_model.rules import formation_at_goal

GOAL = np.array([10.0, 0.0])
DURATION = 4.0


def _at_goal(poses, targets, time, leader=0, goal_tolerance=5.0, slot_tolerance=5.0):
    return formation_at_goal(
        poses, targets, time, leader, GOAL, DURATION, goal_tolerance, slot_tolerance
    )


def _in_place() -> tuple[np.ndarray, np.ndarray]:
    """Three robots, the leader (robot 0) on the goal, the followers on their targets."""
    poses = np.array([[10.0, 0.0, 0.3], [8.0, 2.0, -1.0], [8.0, -2.0, 2.0]])
    return poses, poses.copy()


def test_in_place_after_the_reference_is_at_the_goal():
    poses, targets = _in_place()
    assert _at_goal(poses, targets, DURATION) is np.True_
    assert _at_goal(poses, targets, DURATION + 100.0)


def test_the_reference_must_have_ended_with_no_slack():
    poses, targets = _in_place()
    assert not _at_goal(poses, targets, np.nextafter(DURATION, 0.0))
    assert not _at_goal(poses, targets, np.nan)
    assert _at_goal(poses, targets, DURATION)


@pytest.mark.parametrize("robot", [0, 1, 2])
def test_tolerances_are_inclusive_distances_on_the_plane(robot):
    poses, targets = _in_place()
    # (3, 4) is exactly 5 away; the heading is not looked at.
    poses[robot] += [3.0, 4.0, 2.0]
    assert _at_goal(poses, targets, DURATION, goal_tolerance=5.0, slot_tolerance=5.0)
    tighter = np.nextafter(5.0, 0.0)
    assert not _at_goal(poses, targets, DURATION, goal_tolerance=tighter, slot_tolerance=tighter)


def test_the_leader_is_judged_by_the_goal_and_the_followers_by_their_targets():
    poses, targets = _in_place()
    targets[0] = [-50.0, -50.0, 0.0]  # the leader's own target does not matter
    assert _at_goal(poses, targets, DURATION, slot_tolerance=0.1, goal_tolerance=0.1)
    targets[2, 1] += 0.2  # a follower 0.2 off its target
    assert not _at_goal(poses, targets, DURATION, slot_tolerance=0.1, goal_tolerance=0.1)
    assert _at_goal(poses, targets, DURATION, slot_tolerance=0.2, goal_tolerance=0.1)
    # The same state with robot 2 as the leader: 2.8 map units from the goal (and robot 0,
    # now a follower, 78 from its target).
    assert not _at_goal(poses, targets, DURATION, leader=2, goal_tolerance=2.8, slot_tolerance=80)
    assert _at_goal(poses, targets, DURATION, leader=2, goal_tolerance=2.9, slot_tolerance=80)


def test_a_history_gives_one_answer_per_step_the_same_as_step_by_step():
    poses, targets = _in_place()
    rng = np.random.default_rng(0)
    steps = 12
    history = np.repeat(poses[None], steps, axis=0) + rng.normal(0.0, 0.3, (steps, 3, 3))
    history[9:] = poses  # settled from step 9 on
    target_history = np.repeat(targets[None], steps, axis=0)
    times = 0.5 * np.arange(steps)  # the reference ends at step 8
    answers = _at_goal(history, target_history, times, goal_tolerance=0.2, slot_tolerance=0.2)
    assert answers.shape == (steps,) and answers.dtype == bool
    one_by_one = [
        _at_goal(p, q, t, goal_tolerance=0.2, slot_tolerance=0.2)
        for p, q, t in zip(history, target_history, times, strict=True)
    ]
    assert answers.tolist() == [bool(a) for a in one_by_one]
    assert answers[9:].all() and not answers[:8].any()


def test_step_by_step_matches_the_history_at_the_tolerance_boundary():
    """The one-step path exits early on the leader; its answers are the history's, also for
    distances that land on the tolerance to the last bit."""
    poses, targets = _in_place()
    rng = np.random.default_rng(1)
    steps = 400
    history = np.repeat(poses[None], steps, axis=0)
    history[:, :, :2] += rng.choice([-0.2, -0.1, 0.0, 0.1, 0.2], (steps, 3, 2))
    target_history = np.repeat(targets[None], steps, axis=0)
    times = np.full(steps, DURATION)
    kwargs = {"goal_tolerance": 0.2, "slot_tolerance": 0.2}
    answers = _at_goal(history, target_history, times, **kwargs)
    one_by_one = [
        _at_goal(p, q, t, **kwargs) for p, q, t in zip(history, target_history, times, strict=True)
    ]
    assert answers.tolist() == [bool(a) for a in one_by_one]
    assert 0 < answers.sum() < steps  # both answers occur
    assert all(isinstance(a, np.bool_) for a in one_by_one)
