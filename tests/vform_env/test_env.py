import pickle

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

import vform_env
from vform_env import VFormationEnv, vform_v1, vform_v2
from vform_env.scenario import Scenario
from vform_model.geometry import world_to_body, wrap_to_pi
from vform_model.rules import formation_at_goal


def short_scenario(**kwargs) -> Scenario:
    grid = np.zeros((30, 40), dtype=bool)
    grid[25:, 30:] = True
    return Scenario.from_waypoints(
        grid, np.array([[8.0, 12.0], [16.0, 12.0]]), name="short", **kwargs
    )


def tracking_policy(infos: dict) -> dict:
    """A proportional tracker on the target each robot's infos describe."""
    actions = {}
    for agent, info in infos.items():
        pose = info["pose"]
        if info["parent"] < 0:
            target = info["reference"][1]
        else:
            parent = info["neighbour_poses"][0]  # slot 0 is the parent
            c, s = np.cos(parent[2]), np.sin(parent[2])
            offset = info["offset"]
            target = np.array(
                [
                    parent[0] + c * offset[0] - s * offset[1],
                    parent[1] + s * offset[0] + c * offset[1],
                    parent[2],
                ]
            )
        error = world_to_body(target[:2] - pose[:2], pose[2])
        actions[agent] = np.array([2 * error[0], 2 * error[1], 2 * wrap_to_pi(target[2] - pose[2])])
    return actions


def test_parallel_api():
    parallel_api_test(vform_v1.parallel_env("cluttered", max_steps=60), num_cycles=60)


def test_aec_api():
    api_test(vform_v1.env("cluttered", max_steps=40), num_cycles=40)


def test_versioned_module_is_what_the_package_exports():
    # The unversioned names are the current version's constructors, as in PettingZoo.
    assert vform_env.parallel_env is vform_v2.parallel_env
    assert vform_env.env is vform_v2.env and vform_env.raw_env is vform_v2.raw_env
    assert vform_env.parallel_env().metadata["name"] == "vform_v2"
    raw = vform_v1.raw_env("cluttered", noise=False)
    assert type(raw) is parallel_to_aec_wrapper  # the AEC form, no wrapper around it
    assert isinstance(raw.env, VFormationEnv) and raw.unwrapped is raw.env
    assert raw.env.config.noise is False
    wrapped = vform_v1.env("cluttered")
    assert type(wrapped) is OrderEnforcingWrapper and type(wrapped.env) is parallel_to_aec_wrapper
    assert raw.metadata["name"] == "vform_v1"


def test_default_env_builds_and_spaces_are_shared():
    env = vform_env.parallel_env()
    observations, infos = env.reset(seed=0)
    assert env.possible_agents == [f"robot_{i}" for i in range(5)]
    assert len({id(env.observation_space(a)) for a in env.possible_agents}) == 1
    assert env.action_space("robot_0").shape == (3,)
    assert np.allclose(env.action_space("robot_0").high, [1, 1, np.pi / 4])
    for agent in env.possible_agents:
        assert observations[agent].shape == env.observation_space(agent).shape
        assert observations[agent].dtype == np.float32
    assert infos["robot_2"]["parent"] == -1 and infos["robot_1"]["parent"] == 2
    assert infos["robot_0"]["layer"] == 2 and infos["robot_0"]["parent"] == 1
    assert [infos[a]["agent_index"] for a in env.possible_agents] == list(range(5))
    assert infos["robot_1"]["neighbour_index"].tolist() == [2, 0]  # parent first
    assert infos["robot_0"]["neighbour_mask"].tolist() == [True, False]


@pytest.mark.parametrize("noise", [True, False])
def test_multi_step_determinism(noise):
    rng = np.random.default_rng(7)
    actions = rng.uniform(-1.2, 1.2, size=(300, 5, 3))
    runs = []
    for _ in range(2):
        env = vform_env.parallel_env("cluttered", noise=noise, max_steps=400)
        observations, _ = env.reset(seed=123)
        trace = [np.stack(list(observations.values()))]
        for k in range(300):
            observations, rewards, *_ = env.step(
                dict(zip(env.possible_agents, actions[k], strict=True))
            )
            trace.append(np.stack(list(observations.values())))
            trace.append(np.array(list(rewards.values())))
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a, b)


def test_noise_changes_observations_but_not_true_state():
    quiet = vform_env.parallel_env("cluttered", noise=False)
    noisy = vform_env.parallel_env("cluttered", noise=True)
    obs_quiet, _ = quiet.reset(seed=1)
    obs_noisy, info_noisy = noisy.reset(seed=1)
    assert not np.array_equal(obs_quiet["robot_0"], obs_noisy["robot_0"])
    assert np.array_equal(quiet.true_poses, noisy.true_poses)
    deviation = info_noisy["robot_3"]["pose"] - noisy.true_poses[3]
    assert 0 < np.abs(deviation[:2]).max() < 0.06 and abs(deviation[2]) < np.deg2rad(0.6)


def test_observation_fields():
    env = vform_v1.parallel_env("cluttered", noise=False)
    env.reset(seed=0)
    command = np.array([0.5, -0.2, 0.1])
    observations, *_ = env.step(dict.fromkeys(env.possible_agents, command))
    obs = observations["robot_1"]
    assert np.allclose(obs[0:3], command, atol=1e-6)
    pose, target = env.true_poses[1], env.targets[1]
    assert np.allclose(obs[3:5], world_to_body(target[:2] - pose[:2], pose[2]), atol=1e-5)
    assert np.allclose(
        obs[9:12], np.r_[world_to_body(env.true_poses[2, :2] - pose[:2], pose[2]), 0.0], atol=1e-5
    )
    assert obs[12] == 1.0  # neighbour slot mask
    assert obs[-3:].tolist() == [0.0, 1.0, 0.5]  # follower, left branch, layer 1 of 2
    assert observations["robot_2"][-3] == 1.0


def test_obstacles_reach_observation_and_infos():
    occupancy = np.zeros((30, 40), dtype=bool)
    occupancy[15, 12] = True  # one cell 3 units ahead-left of the leader's path
    scenario = Scenario.from_waypoints(occupancy, np.array([[8.0, 12.0], [30.0, 12.0]]))
    env = vform_v1.parallel_env(scenario, noise=False)
    observations, infos = env.reset(seed=0)
    cells, mask = infos["robot_2"]["obstacles"], infos["robot_2"]["obstacle_mask"]
    assert cells.shape == (env.config.max_obstacles, 2) and mask.tolist() == [True] + [False] * (
        env.config.max_obstacles - 1
    )
    assert np.allclose(cells[mask], [[12.5, 15.5]]) and not cells[~mask].any()
    start = 9 + 4 * env.max_neighbours
    obs = observations["robot_2"]
    assert np.allclose(obs[start : start + 3], [4.5, 3.5, 1.0], atol=1e-5)
    assert obs[start + 3 : start + 6].tolist() == [0.0, 0.0, 0.0]


def test_reward_is_minus_weighted_terms():
    env = vform_v1.parallel_env("cluttered", formation=2.0, effort=0.5, collision=3.0)
    env.reset(seed=0)
    _, rewards, _, _, infos = env.step(
        dict.fromkeys(env.possible_agents, np.array([0.9, 0.3, 0.2]))
    )
    for agent in env.possible_agents:
        terms = {key[7:]: value for key, value in infos[agent].items() if key[:7] == "reward_"}
        assert set(terms) == {"formation", "consensus", "obstacle", "effort", "collision"}
        expected = -(
            2.0 * terms["formation"]
            + 0.5 * terms["consensus"]
            + 0.1 * terms["obstacle"]
            + 0.5 * terms["effort"]
            + 3.0 * terms["collision"]
        )
        assert rewards[agent] == pytest.approx(expected)
        assert terms["effort"] == pytest.approx(0.81 + 0.09 + 0.04)


def test_driving_into_a_wall_counts_a_collision_and_penalises_it():
    occupancy = np.zeros((30, 40), dtype=bool)
    occupancy[:, 20] = True
    scenario = Scenario.from_waypoints(occupancy, np.array([[8.0, 15.0], [14.0, 15.0]]))
    env = vform_v1.parallel_env(scenario, noise=False, max_steps=200)
    env.reset(seed=0)
    totals, penalised = 0, False
    for _ in range(150):
        _, _, _, _, infos = env.step(dict.fromkeys(env.possible_agents, np.array([1.0, 0.0, 0.0])))
        totals = infos["robot_2"]["collisions_total"]
        penalised |= infos["robot_2"]["reward_collision"] > 0
    assert totals >= 1 and penalised
    assert env.true_poses[:, 0].max() < 20.0


def test_tracking_policy_reaches_the_goal_and_terminates():
    env = vform_env.parallel_env(short_scenario())
    _, infos = env.reset(seed=0)
    history = [(env.true_poses, env.targets, env.time)]
    terminated = False
    for _ in range(env.max_steps):
        _, _, terminations, truncations, infos = env.step(tracking_policy(infos))
        history.append((env.true_poses, env.targets, env.time))
        if any(terminations.values()):
            terminated = all(terminations.values()) and not any(truncations.values())
            break
    assert terminated
    # It ended at the first step at which the rule holds, the rule the metrics score by.
    poses, targets, times = (np.array(column) for column in zip(*history, strict=True))
    cfg, reference = env.config, env.reference
    at_goal = formation_at_goal(
        poses,
        targets,
        times,
        env.formation.leader,
        reference.poses[-1, :2],
        reference.duration,
        cfg.goal_tolerance,
        cfg.slot_tolerance,
    )
    assert at_goal[-1] and not at_goal[:-1].any()
    assert env.agents == []
    assert np.hypot(*(env.true_poses[2, :2] - [16.0, 12.0])) < 0.5
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_truncation_at_max_steps():
    env = vform_env.parallel_env("cluttered", max_steps=3)
    env.reset(seed=0)
    zero = dict.fromkeys(env.possible_agents, np.zeros(3))
    for step in range(3):
        _, _, terminations, truncations, _ = env.step(zero)
        assert all(truncations.values()) == (step == 2)
        assert not any(terminations.values())


def test_out_of_range_actions_are_clipped_and_counted():
    env = vform_env.parallel_env("cluttered", noise=False)
    env.reset(seed=0)
    actions = dict.fromkeys(env.possible_agents, np.zeros(3))
    actions["robot_4"] = np.array([5.0, 0.0, -3.0])
    _, _, _, _, infos = env.step(actions)
    assert infos["robot_4"]["action_clipped"] and infos["robot_4"]["clipped_actions"] == 1
    assert not infos["robot_0"]["action_clipped"]
    assert np.allclose(env.commands[4], [1.0, 0.0, -np.pi / 4])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.update(robot_1=np.array([np.nan, 0, 0])), "robot_1: action contains NaN"),
        (
            lambda a: a.update(robot_3=np.array([0.0, np.inf, 0])),
            "robot_3: action contains NaN or inf",
        ),
        (lambda a: a.update(robot_0=np.zeros(2)), r"robot_0: action must have shape \(3,\)"),
        (lambda a: a.update(robot_2="fast"), "robot_2: action is not numeric"),
        (lambda a: a.pop("robot_4"), r"missing action\(s\) for \['robot_4'\]"),
        (lambda a: a.update(robot_9=np.zeros(3)), r"unknown agent\(s\) \['robot_9'\]"),
    ],
)
def test_bad_actions_raise_naming_the_agent_and_change_nothing(change, message):
    env = vform_env.parallel_env("cluttered")
    env.reset(seed=0)
    before = env.true_poses
    actions = dict.fromkeys(env.possible_agents, np.zeros(3))
    change(actions)
    with pytest.raises(ValueError, match=message):
        env.step(actions)
    assert np.array_equal(env.true_poses, before) and env.steps == 0


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_robot": 5}, "unknown env option"),
        ({"spacing": -1.0}, "spacing"),
        ({"num_robots": 1}, "num_robots"),
        ({"noise": "on"}, "noise"),
        ({"max_steps": 0}, "max_steps"),
        ({"safety_radius": 1.0}, "safety_radius"),
        ({"max_nearby": -1}, "max_nearby"),
        ({"max_nearby": 2.0}, "max_nearby"),
    ],
)
def test_invalid_configuration_fails_at_construction(overrides, message):
    with pytest.raises(ValueError, match=message):
        vform_env.parallel_env("cluttered", **overrides)


def test_start_inside_an_obstacle_fails_at_construction():
    occupancy = np.zeros((30, 40), dtype=bool)
    occupancy[8:10, 4:6] = True  # where robot_4's slot is
    scenario = Scenario.from_waypoints(occupancy, np.array([[8.0, 12.0], [30.0, 12.0]]))
    with pytest.raises(ValueError, match=r"robot_4: start position .* inside an obstacle"):
        vform_env.parallel_env(scenario)
    with pytest.raises(ValueError, match="unknown scenario 'nowhere'"):
        vform_env.parallel_env("nowhere")
    with pytest.raises(ValueError, match="render_mode"):
        vform_env.parallel_env("cluttered", render_mode="video")


@pytest.mark.parametrize("n", [2, 3, 4, 9])
def test_any_number_of_robots(n):
    env = vform_env.parallel_env("open", num_robots=n)
    observations, infos = env.reset(seed=0)
    assert len(observations) == n
    observations, *_ = env.step(dict.fromkeys(env.possible_agents, np.zeros(3)))
    assert all(o.shape == env.observation_space("robot_0").shape for o in observations.values())


def test_ezpickle_round_trip():
    env = vform_env.parallel_env("cluttered", num_robots=7, noise=False, formation=3.0)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.possible_agents == env.possible_agents
    assert clone.config == env.config
    a, _ = env.reset(seed=5)
    b, _ = clone.reset(seed=5)
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_rgb_array_render():
    env = vform_env.parallel_env("cluttered", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    rows, cols = env.grid.shape
    assert frame.shape[0] == rows * (frame.shape[1] // cols)
    # Robots are drawn in red: some pixels must be red, and obstacles dark.
    assert np.any(np.all(frame == [220, 60, 50], axis=-1))
    assert np.any(np.all(frame == [30, 30, 30], axis=-1))
    assert vform_env.parallel_env("cluttered").render() is None


def test_nearby_robots_are_those_within_sensing_radius_nearest_first():
    env = vform_env.parallel_env("open", num_robots=7, noise=False, sensing_radius=2.5)
    _, infos = env.reset(seed=0)
    poses = env.true_poses
    assert env.max_nearby == 6  # min(max_nearby = 8, N - 1)
    for i, agent in enumerate(env.possible_agents):
        distance = np.hypot(*(poses[:, :2] - poses[i, :2]).T)
        expected = [j for j in np.argsort(distance, kind="stable") if j != i and distance[j] <= 2.5]
        index, mask = infos[agent]["nearby_index"], infos[agent]["nearby_mask"]
        assert index[mask].tolist() == expected and mask.tolist() == [
            k < len(expected) for k in range(6)
        ]
        assert (index[~mask] == -1).all() and not infos[agent]["nearby_poses"][~mask].any()
        assert np.allclose(infos[agent]["nearby_poses"][mask], poses[expected])
    near = infos["robot_3"]["nearby_index"].tolist()
    assert near[0] >= 0 and 0 not in near


def test_the_range_sensor_reports_the_max_nearby_nearest():
    # The K nearest of those in range, nearest first, in fixed-width infos.
    env = vform_env.parallel_env(
        "open", num_robots=7, noise=False, sensing_radius=50.0, max_nearby=2
    )
    _, infos = env.reset(seed=0)
    poses = env.true_poses
    for i, agent in enumerate(env.possible_agents):
        distance = np.hypot(*(poses[:, :2] - poses[i, :2]).T)
        nearest = [j for j in np.argsort(distance, kind="stable") if j != i][:2]
        assert infos[agent]["nearby_index"].tolist() == nearest
        assert infos[agent]["nearby_mask"].all()


def test_human_render_opens_a_pygame_window(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # a window without a screen
    env = vform_env.parallel_env("cluttered", render_mode="human", max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        env.step(dict.fromkeys(env.possible_agents, np.zeros(3)))
    assert env._renderer is not None and env._renderer._window is not None
    env.close()
    assert env._renderer is None


def test_zero_obstacle_slots_are_allowed():
    env = vform_v1.parallel_env("paper", obs_obstacles=0, max_obstacles=0)
    observations, infos = env.reset(seed=0)
    assert observations["robot_0"].shape == (9 + 4 * env.max_neighbours + 3,)
    assert infos["robot_0"]["obstacles"].shape == (0, 2)
    assert infos["robot_0"]["obstacle_mask"].shape == (0,)


def test_numpy_scalars_are_valid_overrides():
    env = vform_env.parallel_env(
        "open", num_robots=np.int64(4), noise=np.True_, formation=np.float32(2)
    )
    assert len(env.possible_agents) == 4 and env.noise
