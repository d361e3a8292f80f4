import numpy as np
import pytest

from vform_env.trajectory import ReferenceTrajectory, resample_polyline, time_parameterize


def test_straight_path_accelerates_cruises_and_stops():
    path = resample_polyline(np.array([[0.0, 0.0], [20.0, 0.0]]), 0.1)
    ref = time_parameterize(path, nominal_speed=0.5, max_accel=0.5)
    assert ref.speed[0] == ref.speed[-1] == 0.0
    assert ref.speed.max() == pytest.approx(0.5)
    assert ref.length == pytest.approx(20.0)
    # Accelerating 0 -> 0.5 at 0.5 takes 1 s and 0.25 units, twice, plus 19.5 units cruising.
    assert ref.duration == pytest.approx(2.0 + 19.5 / 0.5, rel=0.01)
    assert np.allclose(ref.sample([-1.0, 1e9]), [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    assert np.allclose(ref.velocity(1e9), 0.0)


def test_turns_respect_the_yaw_rate_and_outer_follower_limits():
    angles = np.linspace(0.0, np.pi, 400)
    arc = np.column_stack((5.0 * np.sin(angles), 5.0 * (1.0 - np.cos(angles))))
    path = np.vstack((np.column_stack((np.linspace(-5, 0, 50), np.zeros(50)))[:-1], arc))
    offsets = np.array([[-1.41, 1.41], [-2.83, 2.83], [-1.41, -1.41], [-2.83, -2.83]])
    ref = time_parameterize(path, nominal_speed=1.0, follower_offsets=offsets)
    t = np.linspace(0.0, ref.duration, 4000)
    poses = ref.sample(t)
    velocity = np.gradient(poses[:, :2], t, axis=0)
    yaw_rate = np.gradient(poses[:, 2], t)
    assert np.abs(yaw_rate).max() <= np.pi / 4 * 1.0
    speed = np.hypot(*velocity.T)
    for ox, oy in offsets:  # a rigid V: follower velocity = v + w x r in the leader frame
        follower = np.hypot(speed - yaw_rate * oy, yaw_rate * ox)
        assert follower.max() <= 1.0


def test_heading_is_unwrapped_along_the_tangent():
    circle = (
        np.column_stack(
            (np.cos(np.linspace(0, 4 * np.pi, 800)), np.sin(np.linspace(0, 4 * np.pi, 800)))
        )
        * 10
    )
    ref = time_parameterize(circle, nominal_speed=0.5)
    assert np.all(np.diff(ref.poses[:, 2]) > -1e-9)  # counter-clockwise, never jumps
    assert ref.poses[-1, 2] - ref.poses[0, 2] == pytest.approx(4 * np.pi, abs=0.05)


def test_segment_and_waypoints():
    ref = ReferenceTrajectory.from_waypoints(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    segment = ref.segment(5.0, 5, 0.1)
    assert segment.shape == (6, 3) and np.allclose(segment[0], ref.sample(5.0))
    assert np.allclose(ref.goal[:2], [10.0, 10.0]) and np.allclose(ref.start[:2], [0.0, 0.0])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"nominal_speed": 0.0}, "nominal_speed"),
        ({"max_accel": -1.0}, "max_accel"),
        ({"yaw_rate_margin": 1.5}, "yaw_rate_margin"),
    ],
)
def test_bad_limits_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        time_parameterize(np.array([[0.0, 0.0], [1.0, 0.0]]), **kwargs)


def test_degenerate_inputs_raise():
    with pytest.raises(ValueError, match="distinct"):
        time_parameterize(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="increase strictly"):
        ReferenceTrajectory(np.array([0.0, 0.0]), np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        ReferenceTrajectory.from_waypoints(np.array([[0.0, 0.0], [np.nan, 1.0]]))
