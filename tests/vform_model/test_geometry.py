import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vform_model.geometry import (
    body_to_world,
    euler_rollout,
    euler_step,
    offset_point,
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


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_wrap_lands_in_range_on_the_same_angle(angle):
    wrapped = wrap_to_pi(angle)
    assert -np.pi <= wrapped < np.pi
    turns = (angle - wrapped) / (2 * np.pi)
    assert turns == pytest.approx(round(turns), abs=1e-6)


@settings(max_examples=300, deadline=None)
@given(st.floats(-np.pi, np.pi, allow_nan=False, exclude_max=True))
def test_wrap_leaves_an_angle_in_range_unchanged(angle):
    # To the bit, but for the last ulps below pi, where a - 2 pi + 2 pi rounds.
    assert wrap_to_pi(angle) == pytest.approx(angle, rel=0, abs=1e-15)
    if angle < 3.0:
        assert wrap_to_pi(angle) == angle


def test_wrap_is_one_definition_for_arrays_and_kernels():
    @numba.njit
    def kernel(values):
        out = np.empty_like(values)
        for i in range(values.size):
            out[i] = wrap_to_pi(values[i])
        return out

    values = np.linspace(-20.0, 20.0, 101)
    assert np.array_equal(kernel(values), wrap_to_pi(values))
    assert wrap_to_pi(values.reshape(-1, 1)).shape == (101, 1)


def test_offset_point_is_the_rotated_offset():
    x, y = offset_point(1.0, 2.0, np.pi / 2, 3.0, 0.5)
    assert (x, y) == pytest.approx((1.0 - 0.5, 2.0 + 3.0))
