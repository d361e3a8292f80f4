import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import vform_env
from vform_env import scenarios, suites
from vform_env.gridmap import GridMap, MapFormatError
from vform_env.planning import NoPathError, obstacle_distance
from vform_env.scenario import Scenario


@pytest.mark.parametrize("name", scenarios.names())
def test_every_scenario_builds_deterministically_and_runs(name):
    first, second = scenarios.get_scenario(name, 3), scenarios.get_scenario(name, 3)
    assert first.content_hash() == second.content_hash()
    assert np.array_equal(first.path, second.path)
    # The leader's path never enters an obstacle and the env accepts the start.
    assert not first.grid.is_occupied(first.path).any() or first.extra_obstacles
    env = vform_env.parallel_env(first)
    env.reset(seed=0)
    env.step(dict.fromkeys(env.possible_agents, np.zeros(3)))


def test_forest_depends_on_its_seed():
    assert (
        scenarios.get_scenario("forest", 0).content_hash()
        != scenarios.get_scenario("forest", 1).content_hash()
    )


def test_paper_scenario_has_four_extra_obstacles_on_or_beside_the_planned_path():
    paper = scenarios.get_scenario("paper")
    assert len(paper.extra_obstacles) >= 4
    assert paper.raw_path is not None
    base = paper.grid.occupancy.copy()
    for row0, col0, row1, col1 in paper.extra_obstacles:
        assert base[row0:row1, col0:col1].all()
    # Without the extras, the path keeps the planning clearance; each extra lies within
    # the barrier radius r_obs = 2.5 of it (the leader must react to every one), and at
    # least one overlaps it.
    extras = np.zeros_like(base)
    for row0, col0, row1, col1 in paper.extra_obstacles:
        extras[row0:row1, col0:col1] = True
    clean = GridMap(base & ~extras)
    assert obstacle_distance(clean, paper.path).min() >= scenarios.PAPER_CLEARANCE - 1e-6
    assert GridMap(extras).clearance(paper.path).min() < 0  # the path runs into an extra
    for row0, col0, row1, col1 in paper.extra_obstacles:
        one = np.zeros_like(base)
        one[row0:row1, col0:col1] = True
        assert GridMap(one).clearance(paper.path).min() < 2.5  # inside the barrier radius


def test_env_accepts_name_or_scenario_and_defaults_to_paper():
    env = vform_env.parallel_env()
    assert env.scenario.name == "paper"
    custom = scenarios.get_scenario("maze")
    assert vform_env.parallel_env(custom).scenario is custom


def test_from_grid_plans_on_user_maps(tmp_path):
    occupancy = np.zeros((40, 60), dtype=bool)
    occupancy[10:30, 28:32] = True
    np.save(tmp_path / "map.npy", occupancy)
    Image.fromarray(np.where(np.flipud(occupancy), 0, 255).astype(np.uint8)).save(
        tmp_path / "m.png"
    )
    Image.fromarray(np.where(np.flipud(occupancy), 0, 255).astype(np.uint8)).save(
        tmp_path / "m.pgm"
    )
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 1.0\norigin: [0.0, 0.0, 0.0]\n")
    hashes = set()
    for source in (occupancy, tmp_path / "map.npy", tmp_path / "m.png", tmp_path / "m.yaml"):
        scenario = scenarios.from_grid(source, (6.0, 20.0), (54.0, 20.0))
        assert np.allclose(scenario.path[0], [6.0, 20.0]) and np.allclose(
            scenario.path[-1], [54.0, 20.0]
        )
        assert (
            obstacle_distance(scenario.grid, scenario.path).min()
            >= scenarios.PLANNING_CLEARANCE - 1e-6
        )
        hashes.add(scenario.content_hash())
    assert len(hashes) == 1


def test_from_grid_errors_say_what_and_where(tmp_path):
    occupancy = np.zeros((40, 60), dtype=bool)
    occupancy[:, 28:32] = True
    with pytest.raises(ValueError, match="start"):
        scenarios.from_grid(occupancy, (29.0, 20.0), (54.0, 20.0))
    with pytest.raises(ValueError, match=r"goal .*outside the map"):
        scenarios.from_grid(occupancy, (6.0, 20.0), (80.0, 20.0))
    with pytest.raises(NoPathError):
        scenarios.from_grid(occupancy, (6.0, 20.0), (54.0, 20.0))
    with pytest.raises(MapFormatError, match="not found"):
        scenarios.from_grid(tmp_path / "none.png", (6.0, 20.0), (54.0, 20.0))
    with pytest.raises(ValueError, match="unknown scenario"):
        scenarios.get_scenario("papers")


@pytest.mark.parametrize("name", suites.suite_names())
def test_frozen_suites_build_to_their_hashes(name):
    entries = suites.suite(name)
    assert entries
    for entry in entries:
        assert suites.build(entry).content_hash() == entry.content_hash


def test_changed_scenario_is_detected():
    entry = suites.suite("smoke")[0]
    changed = suites.SuiteEntry(entry.scenario, entry.seed, "0" * 64, entry.max_steps)
    with pytest.raises(suites.ScenarioChangedError, match="differs from the frozen"):
        suites.build(changed)
    with pytest.raises(ValueError, match="unknown suite"):
        suites.suite("huge")


def test_standard_suite_covers_every_family():
    families = {entry.scenario for entry in suites.suite("standard")}
    assert {"paper", "open", "corridor", "forest", "maze"} <= families


def test_scenarios_and_episodes_are_identical_across_processes():
    code = (
        "import numpy as np, vform_env\n"
        "from vform_env import scenarios\n"
        "s = scenarios.get_scenario('forest', 2)\n"
        "env = vform_env.parallel_env(s)\n"
        "obs, _ = env.reset(seed=11)\n"
        "acts = np.random.default_rng(0).uniform(-1, 1, (50, len(env.agents), 3))\n"
        "for a in acts: obs, *_ = env.step(dict(zip(env.possible_agents, a)))\n"
        "print(s.content_hash(), float(np.sum([o.astype(float).sum() for o in obs.values()])))\n"
    )
    outputs = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
        ).stdout
        for _ in range(2)
    }
    assert len(outputs) == 1


def test_user_paths_must_stay_on_the_map_and_types_are_checked():
    occupancy = np.zeros((20, 40), dtype=bool)
    with pytest.raises(ValueError, match=r"path point .* is outside the map"):
        Scenario.from_waypoints(occupancy, np.array([[5.0, 5.0], [80.0, 5.0]]))
    with pytest.raises(ValueError, match="grid must be a GridMap"):
        Scenario("raw", occupancy, np.array([[1.0, 1.0], [5.0, 1.0]]))
    with pytest.raises(ValueError, match="formation must be a FormationSpec"):
        Scenario("bad", GridMap(occupancy), np.array([[1.0, 1.0], [5.0, 1.0]]), formation=5)
    # A path through an obstacle is allowed: avoiding what the reference runs into is the task.
    occupancy[:, 20] = True
    crossing = Scenario.from_waypoints(occupancy, np.array([[5.0, 5.0], [35.0, 5.0]]))
    assert crossing.grid.is_occupied(crossing.path).any()


def test_registry_is_immutable():
    with pytest.raises(TypeError):
        scenarios._BUILDERS["mine"] = scenarios._BUILDERS["open"]


def _blocked_scenario(constructor: str, where: str):
    """A scenario built by ``constructor`` whose start or goal cell is occupied."""
    occupancy = np.zeros((40, 60), dtype=bool)
    start, goal = (6.5, 20.5), (54.5, 20.5)
    row, col = (20, 6) if where == "start" else (20, 54)
    occupancy[row, col] = True
    if constructor == "Scenario":
        return Scenario("mine", GridMap(occupancy), np.array([start, goal]))
    if constructor == "from_waypoints":
        return Scenario.from_waypoints(occupancy, np.array([start, goal]), name="mine")
    return scenarios.from_grid(occupancy, start, goal, name="mine", clearance=0.0)


@pytest.mark.parametrize("where", ["start", "goal"])
@pytest.mark.parametrize("constructor", ["Scenario", "from_waypoints", "from_grid"])
def test_start_or_goal_in_an_obstacle_is_refused_by_every_constructor(constructor, where):
    with pytest.raises(ValueError, match=rf"'mine'.*{where} .*inside an obstacle") as exc_info:
        _blocked_scenario(constructor, where)
    x = "54.5" if where == "goal" else "6.5"
    assert x in str(exc_info.value)  # the message gives the point


@pytest.mark.parametrize("where", ["start", "goal"])
@pytest.mark.parametrize("name", scenarios.names())
def test_no_registry_family_can_hold_a_blocked_start_or_goal(name, where):
    built = scenarios.get_scenario(name)
    point = built.path[0] if where == "start" else built.path[-1]
    assert not built.grid.is_occupied(point)
    rows, cols = built.grid.world_to_cell(point)
    blocked = built.grid.with_cells(np.array([[rows, cols]]))
    with pytest.raises(ValueError, match=rf"scenario '{name}': {where} .*inside an obstacle"):
        dataclasses.replace(built, grid=blocked)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: scenarios.get_scenario("forest", -1), "seed must be an int >= 0"),
        (lambda: scenarios.get_scenario("forest", 1.5), "seed must be an int >= 0"),
        (lambda: scenarios.get_scenario("open", formation=5), "formation must be a FormationSpec"),
        (lambda: scenarios.get_scenario(None), "unknown scenario None"),
        (
            lambda: scenarios.from_grid(np.zeros((10, 10), bool), (1, 1), (8, 8), colour=1),
            r"unknown Scenario field\(s\) \['colour'\]",
        ),
        (
            lambda: Scenario("mine", GridMap(np.zeros((4, 4), bool)), "ab"),
            "'mine': path must be",
        ),
        (
            lambda: Scenario(
                "mine", GridMap(np.zeros((4, 4), bool)), [[1, 1], [2, 2]], nominal_speed=10**400
            ),
            "'mine': nominal_speed",
        ),
    ],
)
def test_bad_scenario_arguments_say_what(call, message):
    with pytest.raises(ValueError, match=message):
        call()
