"""The leader's reference trajectory: a time-parameterised planar path.

A :class:`ReferenceTrajectory` holds samples ``(t, x, y, theta, v)`` and interpolates them at
any time; before ``t = 0`` it holds the first pose and after the end the last pose, with zero
speed. Headings are stored unwrapped (continuous), so interpolation never jumps.

The heading follows the path's tangent; :func:`time_parameterize` can end the reference
with a turn in place to another heading (``final_heading``), which is how a V whose end pose
was fitted to the map (:mod:`vform_env.goal_fit`) comes to face its fitted heading.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ReferenceTrajectory",
    "end_heading",
    "resample_polyline",
    "time_parameterize",
    "truncate_polyline",
]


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


def truncate_polyline(points: np.ndarray, length: float) -> np.ndarray:
    """The first ``length`` map units of a polyline: its points up to that arc length, then
    the point at exactly that arc length (interpolated). ``length`` is clipped to
    ``[0, total length]``."""
    points = np.asarray(points, dtype=float)
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))
    length = float(np.clip(length, 0.0, arc[-1]))
    keep = int(np.searchsorted(arc, length, side="left"))
    end = np.array([np.interp(length, arc, points[:, 0]), np.interp(length, arc, points[:, 1])])
    return np.vstack((points[:keep], end[None]))


def _tangent_heading(path: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Unwrapped tangent heading at every point of ``path`` (arc lengths ``arc``) [rad]."""
    dx, dy = np.gradient(path[:, 0], arc), np.gradient(path[:, 1], arc)
    return np.unwrap(np.arctan2(dy, dx))


def end_heading(path: np.ndarray) -> float:
    """The heading :func:`time_parameterize` gives the last point of ``path`` without a final
    turn, wrapped to ``[-pi, pi]`` [rad]: the direction of the last segment."""
    path = np.asarray(path, dtype=float)
    step = path[-1] - path[-2]  # np.gradient's one-sided difference at the edge
    return float(np.arctan2(step[1], step[0]))


def _final_turn(
    pose: np.ndarray,
    heading: float,
    max_speed: float,
    max_yaw_rate: float,
    max_accel: float,
    reach: float,
    margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Times after the end [s] and poses ``(M, 3)`` of a turn in place from ``pose`` to
    ``heading`` (the short way round), or empty arrays when there is nothing to turn.

    A cosine profile ``theta = theta0 + delta (1 - cos(pi tau / T)) / 2``: zero yaw rate at
    both ends, peak rate ``pi |delta| / (2 T)`` within ``margin * max_yaw_rate`` and
    ``margin * max_speed / reach`` (the outermost follower, ``reach`` from the leader, moves
    at ``reach * w``), peak angular acceleration ``pi^2 |delta| / (2 T^2)`` within
    ``max_accel / reach`` (that follower's tangential acceleration within ``max_accel``).
    """
    delta = float(np.angle(np.exp(1j * (heading - pose[2]))))
    if abs(delta) < 1e-12:
        return np.empty(0), np.empty((0, 3))
    rate = margin * max_yaw_rate
    duration = 0.0
    if reach > 0:
        rate = min(rate, margin * max_speed / reach)
        duration = np.pi * np.sqrt(abs(delta) * reach / (2.0 * max_accel))
    duration = max(duration, np.pi * abs(delta) / (2.0 * rate))
    count = max(16, int(np.ceil(duration / 0.05)))
    tau = duration * np.arange(1, count + 1) / count
    theta = pose[2] + delta * 0.5 * (1.0 - np.cos(np.pi * tau / duration))
    poses = np.column_stack((np.full(count, pose[0]), np.full(count, pose[1]), theta))
    return tau, poses


def time_parameterize(
    path: np.ndarray,
    nominal_speed: float = 0.5,
    max_speed: float = 1.0,
    max_yaw_rate: float = np.pi / 4,
    max_accel: float = 0.5,
    follower_offsets: np.ndarray | None = None,
    yaw_rate_margin: float = 0.8,
    final_heading: float | None = None,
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
        final_heading: ``None``: the reference ends at the path's end, facing along it.
            Otherwise it stops there and turns in place, the short way round, until it faces
            ``final_heading`` [rad] (any multiple of ``2 pi`` off): within ``margin *
            max_yaw_rate``, and slowly enough that the outermost follower keeps within
            ``margin * max_speed`` and ``max_accel`` (zero yaw rate at both ends of the turn).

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
    heading = _tangent_heading(path, arc)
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
    if final_heading is not None:
        if not np.isfinite(final_heading):
            raise ValueError(f"final_heading must be finite, got {final_heading!r}")
        reach = 0.0
        if follower_offsets is not None and len(follower_offsets):
            reach = float(np.hypot(*np.asarray(follower_offsets, dtype=float).T).max())
        tau, turn = _final_turn(
            poses[-1], final_heading, max_speed, max_yaw_rate, max_accel, reach, yaw_rate_margin
        )
        t = np.concatenate((t, t[-1] + tau))
        poses = np.vstack((poses, turn))
        speed = np.concatenate((speed, np.zeros(len(tau))))
    return ReferenceTrajectory(t, poses, speed)
