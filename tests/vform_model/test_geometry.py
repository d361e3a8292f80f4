import numpy as np
import pytest

from vform_model.geometry import (
    body_to_world,
    euler_rollout,
    euler_step,
    rotation,
    world_to_body,
    wrap_to_pi,
)


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (np.pi / 2, np.pi / 2),
        (3 * np.pi / 2, -np.pi / 2),
        (-3 * np.pi, -np.pi),
        (2 * np.pi + 0.1, 0.1),
    ],
)
def test_wrap_to_pi(angle, expected):
    assert wrap_to_pi(angle) == pytest.approx(expected)


def test_wrap_to_pi_keeps_shape_and_range():
    angles = np.linspace(-20, 20, 101).reshape(1, 101)
    wrapped = wrap_to_pi(angles)
    assert wrapped.shape == angles.shape
    assert np.all((wrapped >= -np.pi) & (wrapped < np.pi))
    assert np.allclose(np.sin(wrapped), np.sin(angles)) and np.allclose(
        np.cos(wrapped), np.cos(angles)
    )


def test_body_world_rotations_are_inverse_and_match_matrix():
    rng = np.random.default_rng(0)
    vectors, theta = rng.normal(size=(7, 2)), rng.uniform(-4, 4, size=7)
    world = body_to_world(vectors, theta)
    assert np.allclose(world_to_body(world, theta), vectors)
    assert np.allclose(world[3], rotation(theta[3]) @ vectors[3])


def test_euler_step_is_eq_12():
    pose, command, dt = np.array([1.0, 2.0, 0.5]), np.array([0.3, -0.2, 0.4]), 0.1
    c, s = np.cos(0.5), np.sin(0.5)
    expected = pose + dt * np.array([c * 0.3 + s * 0.2, s * 0.3 - c * 0.2, 0.4])
    assert np.allclose(euler_step(pose, command, dt), expected)


def test_euler_step_is_batched_and_does_not_wrap():
    poses = np.tile([0.0, 0.0, 3.1], (4, 2, 1))
    commands = np.tile([0.0, 0.0, 1.0], (4, 2, 1))
    out = euler_step(poses, commands, 0.1)
    assert out.shape == (4, 2, 3)
    assert np.allclose(out[..., 2], 3.2)


def test_rollout_iterates_step():
    rng = np.random.default_rng(1)
    commands = rng.uniform(-1, 1, size=(5, 3))
    states = euler_rollout(np.zeros(3), commands, 0.1)
    assert states.shape == (6, 3)
    assert np.allclose(states[3], euler_step(states[2], commands[2], 0.1))
