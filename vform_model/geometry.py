"""Planar rigid-body geometry for omnidirectional robots (paper eq. 3, 4 and 12).

Conventions used everywhere in vform:

* a pose is ``[x, y, theta]`` in the world frame, ``theta`` in radians;
* a command is ``[vx, vy, w]`` in the robot's *body* frame (``vx`` forward, ``vy`` to the
  left, ``w`` counter-clockwise);
* batched functions take arrays whose last axis is the pose / command axis, so ``(3,)``,
  ``(N, 3)`` and ``(T, N, 3)`` all work.

The rollout state is never wrapped; only heading *errors* are wrapped to ``[-pi, pi)``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = [
    "body_to_world",
    "euler_rollout",
    "euler_step",
    "offset_point",
    "rotation",
    "world_to_body",
    "wrap_to_pi",
]


@numba.vectorize(["float64(float64)"], cache=True)
def wrap_to_pi(angle):
    """Wraps angles to ``[-pi, pi)``: the one definition in vform, for numpy and kernels.

    A numpy ufunc compiled by numba: it takes a float or an array of any shape (returning
    the same), and compiled kernels call it on scalars. ``a - 2 pi floor((a + pi) / 2 pi)``
    returns an angle already in range unchanged, to the bit, except within an ulp below
    ``pi``, where ``(a + pi) / 2 pi`` rounds up to 1; the correction keeps the result in
    range there too.
    """
    wrapped = angle - 2.0 * math.pi * math.floor((angle + math.pi) / (2.0 * math.pi))
    if wrapped < -math.pi:
        return wrapped + 2.0 * math.pi
    if wrapped >= math.pi:
        return wrapped - 2.0 * math.pi
    return wrapped


@numba.njit(cache=True)
def offset_point(x: float, y: float, theta: float, dx: float, dy: float) -> tuple[float, float]:
    """The world point at body-frame offset ``(dx, dy)`` of the pose ``(x, y, theta)``:
    ``[x, y] + R(theta) [dx, dy]`` — a slot of the V composed with its (virtual) leader's
    pose. Compiled, so kernels and Python share it."""
    c, s = math.cos(theta), math.sin(theta)
    return x + c * dx - s * dy, y + s * dx + c * dy


def rotation(theta: float) -> np.ndarray:
    """The 2x2 rotation matrix ``R(theta)`` taking body-frame vectors to the world frame."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def body_to_world(vectors: np.ndarray, theta: np.ndarray | float) -> np.ndarray:
    """Rotates body-frame planar vectors into the world frame.

    Args:
        vectors: ``(..., 2)`` body-frame vectors.
        theta: Headings broadcastable to ``vectors[..., 0]`` [rad].

    Returns:
        ``(..., 2)`` world-frame vectors.
    """
    vectors = np.asarray(vectors, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack((c * x - s * y, s * x + c * y), axis=-1)


def world_to_body(vectors: np.ndarray, theta: np.ndarray | float) -> np.ndarray:
    """Rotates world-frame planar vectors into the body frame of heading ``theta``.

    The inverse of :func:`body_to_world`.
    """
    vectors = np.asarray(vectors, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack((c * x + s * y, -s * x + c * y), axis=-1)


def euler_step(poses: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
    """One forward-Euler step of the omni kinematics, eq. (12): ``z + dt * R(theta) v``.

    Args:
        poses: ``(..., 3)`` poses ``[x, y, theta]``.
        commands: ``(..., 3)`` body-frame commands ``[vx, vy, w]``.
        dt: Step length [s].

    Returns:
        ``(..., 3)`` poses after ``dt``.
    """
    poses = np.asarray(poses, dtype=float)
    commands = np.asarray(commands, dtype=float)
    world_velocity = body_to_world(commands[..., :2], poses[..., 2])
    out = poses.copy()
    out[..., :2] += dt * world_velocity
    out[..., 2] += dt * commands[..., 2]
    return out


def euler_rollout(pose: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
    """Predicted poses of one robot under a command sequence (eq. 12 iterated).

    Args:
        pose: ``(3,)`` initial pose.
        commands: ``(H, 3)`` body-frame commands.
        dt: Step length [s].

    Returns:
        ``(H + 1, 3)`` poses, the first being ``pose``.
    """
    commands = np.asarray(commands, dtype=float)
    states = np.empty((commands.shape[0] + 1, 3))
    states[0] = pose
    for h in range(commands.shape[0]):
        states[h + 1] = euler_step(states[h], commands[h], dt)
    return states
