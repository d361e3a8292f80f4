import numpy as np
import pytest

from vform_model.formation import FormationSpec
from vform_model.geometry import offset_point


def test_paper_v_of_five():
    f = FormationSpec(5, spacing=2.0, half_angle_deg=45.0).build()
    assert f.leader == 2
    assert f.parent.tolist() == [1, 2, -1, 2, 3]
    assert f.layer.tolist() == [2, 1, 0, 1, 2]
    assert f.branch.tolist() == [1, 1, 0, -1, -1]
    a = np.sqrt(2.0)
    assert np.allclose(f.offsets, [[-2 * a, 2 * a], [-a, a], [0, 0], [-a, -a], [-2 * a, -2 * a]])
    expected = np.zeros((5, 5), dtype=np.int8)
    expected[[0, 1, 3, 4], [1, 2, 2, 3]] = 1
    assert np.array_equal(f.adjacency, expected)
    assert f.layers() == [[2], [1, 3], [0, 4]]
    assert f.reference_distance(0, 1) == pytest.approx(2.0)
    assert f.reference_distance(1, 3) == pytest.approx(2 * a)


@pytest.mark.parametrize("n", [2, 3, 4, 6, 9, 20])
def test_any_size_is_a_connected_tree(n):
    f = FormationSpec(n).build()
    assert (f.parent < 0).sum() == 1 and f.parent[f.leader] == -1
    assert f.adjacency.sum() == n - 1
    # Every robot reaches the leader by following parents.
    for robot in range(n):
        hops, node = 0, robot
        while node != f.leader:
            node = f.parent[node]
            hops += 1
        assert hops == f.layer[robot]
    left, right = (f.branch == 1).sum(), (f.branch == -1).sum()
    assert abs(left - right) <= 1 and left + right == n - 1
    # Followers sit behind the leader, mirrored across its axis.
    assert np.all(f.offsets[f.parent >= 0, 0] < 0)
    assert np.all(np.sign(f.offsets[:, 1]) == f.branch)


def test_neighbour_modes():
    f = FormationSpec(5).build()
    assert f.neighbours(1, "in") == [2]
    assert f.neighbours(1, "undirected") == [2, 0]
    assert f.neighbours(2, "in") == []
    assert sorted(f.neighbours(2, "undirected")) == [1, 3]
    with pytest.raises(ValueError, match="neighbour mode"):
        f.neighbours(1, "all")


def test_custom_leader_index():
    f = FormationSpec(4, leader_index=0).build()
    assert f.leader == 0 and f.parent.tolist() == [-1, 0, 1, 2]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_robots": 1}, "num_robots"),
        ({"spacing": -1.0}, "spacing"),
        ({"spacing": float("nan")}, "spacing"),
        ({"half_angle_deg": 0.0}, "half_angle"),
        ({"half_angle_deg": 120.0}, "half_angle"),
        ({"leader_index": 5}, "leader_index"),
        ({"num_robots": 2.5}, "integer"),
        ({"spacing": True}, "spacing must be a positive finite number, got True"),
        ({"half_angle_deg": "45"}, "half_angle_deg must be in"),
        ({"leader_index": 1.0}, r"leader_index must be None or an int in \[0, 4\], got 1.0"),
    ],
)
def test_invalid_specs_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FormationSpec(**kwargs)


def test_targets_are_the_slots_when_everyone_is_in_place():
    f = FormationSpec(7).build()
    leader_pose = np.array([3.0, -1.0, 0.7])
    slots = f.slot_poses(leader_pose)
    assert np.allclose(f.virtual_leader_targets(slots, leader_pose), slots)


def test_follower_target_follows_its_parent_not_the_reference():
    f = FormationSpec(5).build()
    poses = f.slot_poses(np.array([0.0, 0.0, 0.0]))
    poses[1] += [0.5, -0.2, 0.3]  # robot_1 is off its slot
    targets = f.virtual_leader_targets(poses, np.array([0.0, 0.0, 0.0]))
    rel = f.relative_offset(0)
    c, s = np.cos(poses[1, 2]), np.sin(poses[1, 2])
    assert np.allclose(
        targets[0, :2], poses[1, :2] + [c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]]
    )
    assert targets[0, 2] == pytest.approx(poses[1, 2])


def test_slots_and_targets_are_offsets_composed_with_a_pose():
    # Both are the one composition, offset_point: the same numbers to the bit.
    f = FormationSpec(6, spacing=1.3, half_angle_deg=35.0).build()
    leader_pose = np.array([4.0, -2.5, 2.2])
    slots = f.slot_poses(leader_pose)
    for i in range(f.num_robots):
        expected = offset_point(*leader_pose, *f.offsets[i])
        assert tuple(slots[i, :2]) == expected and slots[i, 2] == leader_pose[2]
    poses = np.random.default_rng(0).uniform(-5.0, 5.0, (f.num_robots, 3))
    targets = f.virtual_leader_targets(poses, leader_pose)
    for i in np.flatnonzero(f.parent >= 0):
        parent = poses[f.parent[i]]
        assert tuple(targets[i, :2]) == offset_point(*parent, *f.relative_offset(i))
        assert targets[i, 2] == parent[2]
    assert np.array_equal(targets[f.leader], leader_pose)
