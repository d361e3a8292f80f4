"""The ``warehouse`` family (issue 15, item 5): a generated 30 x 15 m depot at 0.05 m per
cell with its own length scale, its path in the wide aisles, and people walking the aisles
clear of the shelves; the DMPC drives the V through it to the goal."""

from __future__ import annotations

import numpy as np
import pytest

import vform_env
from controllers.policy import DMPCPolicy
from vform_env.moving import MovingSet
from vform_env.warehouse import LENGTH_SCALE, RESOLUTION, warehouse, with_people
from vform_model.formation import FormationSpec

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def built():
    return {seed: warehouse(seed, FormationSpec()) for seed in SEEDS}


def test_builds_are_deterministic_per_seed_and_differ_across_seeds(built):
    for seed, scenario in built.items():
        again = warehouse(seed, FormationSpec())
        assert again.content_hash() == scenario.content_hash()
        people = with_people(scenario, seed)
        assert with_people(again, seed).content_hash() == people.content_hash()
        assert people.content_hash() != scenario.content_hash()
    assert len({s.content_hash() for s in built.values()}) == len(SEEDS)
    assert len({s.grid.occupancy.tobytes() for s in built.values()}) == len(SEEDS)


def test_a_depot_in_metres_with_its_own_length_scale(built):
    for scenario in built.values():
        assert scenario.name == "warehouse"
        assert scenario.grid.shape == (300, 600) and scenario.grid.resolution == RESOLUTION
        assert scenario.length_scale == LENGTH_SCALE == 0.25
        # The paper's V (spacing 2) at the scale; the reference cruises at the scaled 0.5.
        assert scenario.formation == FormationSpec(spacing=0.5)
        assert scenario.nominal_speed == pytest.approx(0.125)
        occupancy = scenario.grid.occupancy
        assert occupancy[:4].all() and occupancy[-4:].all()  # walls all round
        assert occupancy[:, :4].all() and occupancy[:, -4:].all()
        assert 0.1 < occupancy.mean() < 0.4  # racks, not an empty hall or a solid block
    # Another spacing is taken in metres.
    assert warehouse(0, FormationSpec(spacing=0.6)).formation.spacing == 0.6


def test_start_goal_and_every_slot_of_the_v_are_free_at_the_scaled_radius(built):
    for scenario in built.values():
        env = vform_env.parallel_env(scenario)
        assert env.length_scale == scenario.length_scale
        radius = env.config.robot_radius
        assert radius == pytest.approx(0.3 * LENGTH_SCALE)
        assert env.formation_spec.spacing == pytest.approx(2.0 * LENGTH_SCALE)
        grid = scenario.grid
        assert not grid.is_occupied(scenario.path[[0, -1]]).any()
        goal = env.formation.slot_poses(env.reference.sample(env.reference.duration))
        for slots in (env.start_poses, goal):
            assert grid.contains(slots[:, :2]).all()
            # Clear of the shelves by the scaled barrier radius r_obs, not just the body.
            assert grid.clearance(slots[:, :2], radius).min() >= 2.2 * LENGTH_SCALE
        assert not scenario.goal_fit.changed  # so the V ends where it was planned to


def test_the_path_keeps_to_the_wide_aisles(built):
    for scenario in built.values():
        # Clearance for the whole V (r_obs + the five-robot V's half-width, x S), which no
        # point of a picking aisle (at most 1.4 m wide) has.
        clearance = scenario.grid.clearance(scenario.path)
        assert clearance.min() >= 5.0 * LENGTH_SCALE - RESOLUTION
        length = np.sum(np.hypot(*np.diff(scenario.path, axis=0).T))
        assert 20.0 < length < 40.0  # bay to bay across the 30 m hall
        assert scenario.path[0, 0] < 5.5 and scenario.path[-1, 0] > 24.5  # in the bays


def test_people_walk_the_aisles_clear_of_shelves_start_and_goal(built):
    for seed, scenario in built.items():
        people = with_people(scenario, seed)
        assert people.name == "warehouse-people"
        obstacles = people.moving_obstacles
        assert len(obstacles) == 6
        v_max = vform_env.parallel_env(people).config.v_max
        for person in obstacles:
            assert 0.8 * LENGTH_SCALE <= person.radius <= 1.2 * LENGTH_SCALE
            assert 0 < person.speed <= v_max / 2 + 1e-12
            assert person.mode == "bounce" and len(person.waypoints) == 2
            a, b = person.waypoints
            assert np.count_nonzero(np.abs(b - a) > 1e-9) == 1  # along an aisle's axis
        # Everywhere they go, over a whole bounce of the slowest: clear of every shelf and
        # away from the V's start and goal.
        moving = MovingSet(obstacles)
        radii = np.array([p.radius for p in obstacles])
        for t in np.linspace(0.0, 400.0, 2001):
            centres, _ = moving.state(t)
            assert (scenario.grid.clearance(centres, 0.0) > radii).all()
            for end in scenario.path[[0, -1]]:
                assert (np.hypot(*(centres - end).T) >= 1.5 - 1e-6).all()
        # They walk where the V drives: each stretch passes within 1 m of the path.
        for person in obstacles:
            a, b = person.waypoints
            samples = np.linspace(a, b, 200)
            gaps = np.hypot(*(samples[:, None] - scenario.path[None]).transpose(2, 0, 1))
            assert gaps.min() < 1.0


def test_a_v_too_wide_for_the_bays_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"'warehouse' seed 0.*V of 15 robots") as error:
        warehouse(0, FormationSpec(num_robots=15))
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("people", [False, True], ids=["warehouse", "warehouse-people"])
def test_the_dmpc_drives_the_v_through_the_depot_to_the_goal(people):
    scenario = warehouse(0, FormationSpec())
    if people:
        scenario = with_people(scenario, 0)
    env = vform_env.parallel_env(scenario)
    policy = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    policy.reset()
    collisions, terminated, truncated = 0, False, False
    while env.agents:
        observations, _, terminations, truncations, infos = env.step(
            policy.act(observations, infos)
        )
        collisions += sum(int(info["collisions"]) for info in infos.values())
        terminated |= any(terminations.values())
        truncated |= any(truncations.values())
    assert terminated and not truncated  # reached the goal, in the V, before time ran out
    assert collisions == 0
    leader = env.formation.leader
    assert np.hypot(*(env.true_poses[leader, :2] - scenario.goal)) <= env.config.goal_tolerance
