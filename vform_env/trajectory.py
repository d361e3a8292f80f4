"""The leader's reference trajectory: a time-parameterised planar path.

A :class:`ReferenceTrajectory` holds samples ``(t, x, y, theta, v)`` and interpolates them at
any time; before ``t = 0`` it holds the first pose and after the end the last pose, with zero
speed. Headings are stored unwrapped (continuous), so interpolation never jumps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ReferenceTrajectory", "time_parameterize"]


@dataclass(frozen=True, eq=False)
class ReferenceTrajectory:
    """Samples of the leader's reference.

    Attributes:
        t: ``(K,)`` strictly increasing times, ``t[0] = 0`` [s].
        poses: ``(K, 3)`` ``[x, y, theta]`` [map units, rad], theta unwrapped.
        speed: ``(K,)`` path speed [map units / s].
    """

    t: np.ndarray
    poses: np.ndarray
    speed: np.ndarray
    _yaw_rate: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float).copy()
        poses = np.asarray(self.poses, dtype=float).copy()
        speed = np.asarray(self.speed, dtype=float).copy()
        if t.ndim != 1 or len(t) < 2:
            raise ValueError(f"reference needs at least 2 samples, got t of shape {t.shape}")
        if poses.shape != (len(t), 3) or speed.shape != t.shape:
            raise ValueError(
                f"reference shapes disagree: t {t.shape}, poses {poses.shape}, speed {speed.shape}"
            )
        if not (
            np.all(np.isfinite(t)) and np.all(np.isfinite(poses)) and np.all(np.isfinite(speed))
        ):
            raise ValueError("reference contains NaN or inf")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0):
            raise ValueError("reference times must start at 0 and increase strictly")
        for array in (t, poses, speed):
            array.setflags(write=False)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "speed", speed)
        yaw_rate = np.gradient(poses[:, 2], t) if len(t) > 2 else np.diff(poses[:, 2]) / np.diff(t)
        yaw_rate = np.broadcast_to(yaw_rate, t.shape).copy()
        yaw_rate.setflags(write=False)
        object.__setattr__(self, "_yaw_rate", yaw_rate)

    def __getstate__(self) -> dict:
        return {"t": self.t, "poses": self.poses, "speed": self.speed}

    def __setstate__(self, state: dict) -> None:
        for key, value in state.items():
            object.__setattr__(self, key, value)
        self.__post_init__()

    @property
    def duration(self) -> float:
        """Time at which the reference reaches its final pose [s]."""
        return float(self.t[-1])

    @property
    def start(self) -> np.ndarray:
        return self.poses[0].copy()

    @property
    def goal(self) -> np.ndarray:
        return self.poses[-1].copy()

    @property
    def length(self) -> float:
        """Path length [map units]."""
        return float(np.sum(np.hypot(*np.diff(self.poses[:, :2], axis=0).T)))

    def sample(self, times: np.ndarray | float) -> np.ndarray:
        """Reference poses ``(..., 3)`` at ``times`` (clamped to ``[0, duration]``)."""
        times = np.clip(np.asarray(times, dtype=float), 0.0, self.t[-1])
        return np.stack([np.interp(times, self.t, self.poses[:, k]) for k in range(3)], axis=-1)

    def velocity(self, times: np.ndarray | float) -> np.ndarray:
        """Body-frame velocity ``(..., 3)`` ``[v, 0, w]`` at ``times`` (zero after the end)."""
        times = np.asarray(times, dtype=float)
        active = (times >= 0.0) & (times < self.t[-1])
        v = np.where(active, np.interp(times, self.t, self.speed), 0.0)
        w = np.where(active, np.interp(times, self.t, self._yaw_rate), 0.0)
        return np.stack((v, np.zeros_like(v), w), axis=-1)

    def segment(self, t0: float, steps: int, dt: float) -> np.ndarray:
        """``(steps + 1, 3)`` poses at ``t0, t0 + dt, ..., t0 + steps*dt``: the MPC horizon."""
        return self.sample(t0 + dt * np.arange(steps + 1))

    @classmethod
    def from_waypoints(
        cls,
        waypoints: np.ndarray,
        nominal_speed: float = 0.5,
        spacing: float = 0.1,
        **limits,
    ) -> ReferenceTrajectory:
        """Straight segments through ``waypoints`` ``(K, 2)``, resampled and time-parameterised.

        Corners are rounded by a short moving average so that the heading is continuous;
        ``limits`` go to :func:`time_parameterize`.
        """
        waypoints = np.asarray(waypoints, dtype=float)
        if waypoints.ndim != 2 or waypoints.shape[1] != 2 or len(waypoints) < 2:
            raise ValueError(f"waypoints must be (K >= 2, 2), got shape {waypoints.shape}")
        if not np.all(np.isfinite(waypoints)):
            raise ValueError("waypoints contain NaN or inf")
        path = resample_polyline(waypoints, spacing)
        window = max(1, round(1.0 / spacing))
        if window > 1 and len(path) > 2 * window:
            kernel = np.ones(window) / window
            padded = np.concatenate(
                (np.repeat(path[:1], window, 0), path, np.repeat(path[-1:], window, 0))
            )
            smooth = np.stack(
                [np.convolve(padded[:, k], kernel, mode="same") for k in range(2)], -1
            )[window:-window]
            smooth[0], smooth[-1] = path[0], path[-1]
            path = resample_polyline(smooth, spacing)
        return time_parameterize(path, nominal_speed=nominal_speed, **limits)


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` map units along a polyline, both ends kept."""
    points = np.asarray(points, dtype=float)
    keep = np.concatenate(([True], np.hypot(*np.diff(points, axis=0).T) > 1e-12))
    points = points[keep]
    if len(points) < 2:
        raise ValueError("polyline has fewer than 2 distinct points")
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))
    count = max(2, int(np.ceil(arc[-1] / spacing)) + 1)
    s = np.linspace(0.0, arc[-1], count)
    return np.stack((np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])), axis=-1)


def time_parameterize(
    path: np.ndarray,
    nominal_speed: float = 0.5,
    max_speed: float = 1.0,
    max_yaw_rate: float = np.pi / 4,
    max_accel: float = 0.5,
    follower_offsets: np.ndarray | None = None,
    yaw_rate_margin: float = 0.8,
) -> ReferenceTrajectory:
    """Turns a dense path into a reference trajectory with heading along the tangent.

    The speed at each point is the smallest of ``nominal_speed``, the yaw-rate limit
    ``margin * max_yaw_rate / |kappa|`` and, for every follower offset ``r`` (leader body
    frame), the speed at which that follower would need ``margin * max_speed``
    (a rigid V turning at rate ``w = v kappa`` moves follower ``r`` at ``v |(1 - kappa r_y,
    kappa r_x)|``); then forward / backward passes cap the acceleration to ``max_accel``.
    The reference starts and ends at rest.

    Args:
        path: ``(K, 2)`` points, roughly evenly spaced [map units].
        nominal_speed: Cruise speed [map units / s].
        max_speed: Speed limit of every robot (``v_max``) [map units / s].
        max_yaw_rate: Yaw-rate limit (``w_max``) [rad / s].
        max_accel: Along-path acceleration limit [map units / s^2].
        follower_offsets: ``(N, 2)`` formation offsets in the leader's body frame.
        yaw_rate_margin: Fraction of the limits the reference may use, leaving the
            controllers room to correct errors. The limits hold at the path points; between
            them the sampled reference may exceed its share by a few percent, so keep this
            below about 0.95.

    Returns:
        The trajectory.
    """
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
        raise ValueError(f"path must be (K >= 2, 2), got shape {path.shape}")
    for name, value in (
        ("nominal_speed", nominal_speed),
        ("max_speed", max_speed),
        ("max_yaw_rate", max_yaw_rate),
        ("max_accel", max_accel),
    ):
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be positive, got {value!r}")
    if not 0 < yaw_rate_margin <= 1:
        raise ValueError(f"yaw_rate_margin must be in (0, 1], got {yaw_rate_margin!r}")
    step = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate(([True], step > 1e-12))
    path = path[keep]
    if len(path) < 2:
        raise ValueError("path has fewer than 2 distinct points: nothing to follow")
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))))
    dx, dy = np.gradient(path[:, 0], arc), np.gradient(path[:, 1], arc)
    heading = np.unwrap(np.arctan2(dy, dx))
    kappa = np.abs(np.gradient(heading, arc))
    limit = np.full(len(path), min(nominal_speed, max_speed * yaw_rate_margin))
    with np.errstate(divide="ignore"):
        limit = np.minimum(limit, yaw_rate_margin * max_yaw_rate / kappa)
    if follower_offsets is not None and len(follower_offsets):
        offsets = np.asarray(follower_offsets, dtype=float)
        # Signed curvature matters for which branch is on the outside of the turn.
        signed = np.gradient(heading, arc)[:, None]
        gain = np.hypot(1.0 - signed * offsets[None, :, 1], signed * offsets[None, :, 0])
        limit = np.minimum(limit, yaw_rate_margin * max_speed / gain.max(axis=1))
    limit[0] = limit[-1] = 0.0
    speed = limit.copy()
    ds = np.diff(arc)
    for i in range(1, len(speed)):
        speed[i] = min(speed[i], np.sqrt(speed[i - 1] ** 2 + 2 * max_accel * ds[i - 1]))
    for i in range(len(speed) - 2, -1, -1):
        speed[i] = min(speed[i], np.sqrt(speed[i + 1] ** 2 + 2 * max_accel * ds[i]))
    # Trapezoidal integration of dt = ds / v; the mean speed of a segment is > 0 except
    # for a zero-length path, which the checks above exclude.
    mean_speed = 0.5 * (speed[1:] + speed[:-1])
    t = np.concatenate(([0.0], np.cumsum(ds / np.maximum(mean_speed, 1e-9))))
    poses = np.column_stack((path, heading))
    return ReferenceTrajectory(t, poses, speed)
