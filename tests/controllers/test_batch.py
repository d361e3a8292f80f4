"""The compiled team step (controllers.batch) against the per-robot loop it replaces: the
same commands, predictions, iterations, statuses, fallbacks and costs, step after step, on
the env (N = 5 and 51) and on synthetic steps that exercise every input: a lossy delayed
channel, silence holds, moving obstacles, failed robots' fixed poses, nearby robots, the
undirected topology and solver failures. And the stacked reading of a large team's infos
(controllers.packed) against the per-robot pass: the same values, the same refusals."""

from __future__ import annotations

import numpy as np
import pytest

import vform_env
from controllers import infos as infos_module
from controllers.config import DMPCConfig
from controllers.dmpc import DMPCTeam
from controllers.packed import LinkAges, Ragged
from controllers.policy import DMPCPolicy
from vform_env import scenarios
from vform_env.moving import MovingObstacle
from vform_model.formation import FormationSpec
from vform_model.geometry import euler_rollout

TOLERANCE = 1e-9  # far below the solver's (5e-3 on the projected gradient)


def assert_same_report(batched, loop, step):
    for name in ("commands", "predictions", "iterations", "cost"):
        a, b = getattr(batched, name), getattr(loop, name)
        assert a.shape == b.shape, (name, step)
        np.testing.assert_allclose(a, b, rtol=0, atol=TOLERANCE, err_msg=f"{name} at step {step}")
    assert batched.status == loop.status, step
    assert batched.outcome == loop.outcome, step
    assert np.all(batched.solve_time > 0) and np.all(np.isfinite(batched.solve_time))


def twins(formation, config=None, history=2):
    return (
        DMPCTeam(formation, config, history=history),
        DMPCTeam(formation, config, history=history, batched=False),
    )


def assert_same_state(batched, loop):
    for a, b in zip(batched.robots, loop.robots, strict=True):
        for name in ("plan", "hold_point"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None) == (y is None), name
            if x is not None:
                np.testing.assert_allclose(x, y, rtol=0, atol=TOLERANCE)
        assert a.plan_age == b.plan_age
    assert batched.bus.messages == loop.bus.messages


@pytest.mark.parametrize(("scenario", "robots"), [("paper", 5), ("open", 51)])
def test_batched_step_gives_the_per_robot_loops_commands_on_the_env(scenario, robots):
    env = vform_env.parallel_env(scenario, num_robots=robots, noise=True)
    policy = DMPCPolicy.from_env(env)
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    team = DMPCTeam(base.formation, policy.team.config, batched=False)
    reference = DMPCPolicy(list(base.possible_agents), team, policy.channel)
    observations, infos = env.reset(seed=1)
    policy.reset()
    reference.reset()
    for step in range(25):
        actions = policy.act(observations, infos)
        reference.act(observations, infos)
        assert_same_report(policy.last_report, reference.last_report, step)
        observations, *_, infos = env.step(actions)
    assert_same_state(policy.team, reference.team)


def synthetic_inputs(rng, formation, poses, H, with_moving, with_fixed, with_ages):
    n = formation.num_robots
    obstacles = [rng.uniform(-8, 8, (rng.integers(0, 12), 2)) + poses[i, :2] for i in range(n)]
    reference = np.zeros((H + 3, 3))
    reference[:, 0] = poses[formation.leader, 0] + 0.05 * np.arange(H + 3)
    reference[:, 1] = poses[formation.leader, 1]
    near = []
    for i in range(n):
        gap = np.hypot(*(poses[:, :2] - poses[i, :2]).T)
        near.append([int(j) for j in np.flatnonzero(gap < 3.5) if j != i])
    moving = fixed = ages = None
    if with_moving:
        moving = []
        for i in range(n):
            q = int(rng.integers(0, 3))
            moving.append(
                (
                    poses[i, :2] + rng.uniform(-3, 3, (q, 2)),
                    rng.uniform(-0.5, 0.5, (q, 2)),
                    rng.uniform(0.3, 0.8, q),
                )
            )
    if with_fixed:
        fixed = [
            [poses[i] + rng.uniform(-2, 2, 3) for _ in range(int(rng.integers(0, 2)))]
            for i in range(n)
        ]
    if with_ages:
        ages = []
        for i in range(n):
            senders = formation.neighbours(i, "undirected")
            # Some links silent (-1), some missing from the dict, most a few steps old.
            ages.append(
                {
                    int(j): int(rng.choice([-1, 0, 1, 2, 3, 12]))
                    for j in senders
                    if rng.random() < 0.9
                }
            )
    return obstacles, reference, near, moving, fixed, ages


@pytest.mark.parametrize(
    ("mode", "layers", "moving", "fixed", "ages"),
    [
        ("in", "virtual_leader", True, True, True),
        ("undirected", "virtual_leader", False, True, True),
        ("undirected", "none", True, False, False),
        ("in", "virtual_leader", False, False, False),
    ],
)
def test_batched_step_matches_the_loop_on_every_kind_of_input(mode, layers, moving, fixed, ages):
    config = DMPCConfig(consensus_neighbours=mode, second_layer_formation=layers)
    formation = FormationSpec(9).build()
    H = config.horizon
    batched, loop = twins(formation, config, history=5)
    rng = np.random.default_rng(7)
    poses = np.column_stack((formation.offsets, np.zeros(formation.num_robots)))
    poses[:, :2] += rng.normal(0, 0.2, poses[:, :2].shape)
    outcomes, held = set(), 0
    for step in range(20):
        inputs = synthetic_inputs(rng, formation, poses, H, moving, fixed, ages)
        obstacles, reference, near, moving_in, fixed_in, ages_in = inputs
        # Robot 2's cost overflows for longer than a plan lasts: its solves (and its
        # children's, anchored on its prediction) fail, they shift their plans, then stop.
        poses[2, :2] = 1e200 if 10 <= step < 18 else poses[2, :2]
        if step == 18:
            poses[2, :2] = formation.offsets[2]
        with np.errstate(over="ignore", invalid="ignore"):
            a = batched.step(poses, obstacles, reference, near, ages_in, moving_in, fixed_in)
            b = loop.step(poses, obstacles, reference, near, ages_in, moving_in, fixed_in)
        assert_same_report(a, b, step)
        assert_same_state(batched, loop)
        outcomes.update(a.outcome)
        held += sum(robot.hold_point is not None for robot in batched.robots)
        for i in range(formation.num_robots):
            poses[i] = euler_rollout(poses[i], a.commands[i : i + 1], config.dt)[1]
        poses[:, :2] += rng.normal(0, 0.01, poses[:, :2].shape)
    assert outcomes == {"solved", "shifted", "stopped"}
    assert (held > 0) == ages  # silent parents: holds


def test_stacked_reading_and_batched_step_match_the_per_robot_pipeline(monkeypatch):
    # 21 robots (read stacked, STACK_FROM = 16) over a lossy delayed channel, a disc
    # crossing the V's way and a robot failing: the policy's whole pipeline, stacked reading
    # and compiled step, against the per-robot reading and loop on the same infos.
    base = scenarios.get_scenario("open", 0, FormationSpec(21))
    disc = MovingObstacle(0.6, 0.5, [[26.0, 33.0], [26.0, 40.0]], "once", 0.0)
    env = vform_env.parallel_env(
        base.with_moving((disc,)),
        num_robots=21,
        comm_delay=2,
        comm_loss=0.2,
        failures=("robot_3@1.0:stop",),
        noise=True,
    )
    assert len(env.possible_agents) >= infos_module.STACK_FROM
    policy = DMPCPolicy.from_env(env)
    team = DMPCTeam(env.formation, policy.team.config, history=policy.team.bus._history)
    team.batched = False
    reference = DMPCPolicy(list(env.possible_agents), team, policy.channel)
    observations, infos = env.reset(seed=3)
    policy.reset()
    reference.reset()
    sensed = aged = 0
    for step in range(30):
        actions = policy.act(observations, infos)
        with monkeypatch.context() as patch:
            patch.setattr(infos_module, "STACK_FROM", 10**9)  # the per-robot pass
            reference.act(observations, infos)
        assert_same_report(policy.last_report, reference.last_report, step)
        sensed += sum(int(info["moving_mask"].sum()) for info in infos.values())
        aged += sum(int(info["neighbour_age"].max() > 0) for info in infos.values())
        observations, *_, infos = env.step(actions)
    assert len(policy.active) == 20  # the failed robot left the team
    assert sensed > 0 and aged > 0
    assert_same_state(policy.team, reference.team)


def reading(infos, agents, n, stacked, monkeypatch):
    with monkeypatch.context() as patch:
        if not stacked:
            patch.setattr(infos_module, "STACK_FROM", 10**9)
        rows = [infos[a] for a in agents]
        local = {i: i for i in range(n)}
        return (
            infos_module.read_infos(infos, agents, {a: i for i, a in enumerate(agents)}, n // 2, 5),
            infos_module.read_ages(rows, agents, local),
            infos_module.read_moving(rows, agents),
        )


def test_stacked_reading_gives_the_per_robot_pass_values(monkeypatch):
    env = vform_env.parallel_env("open", num_robots=21, comm_delay=1, comm_loss=0.3)
    agents = list(env.possible_agents)
    observations, infos = env.reset(seed=0)
    for _ in range(3):
        observations, *_, infos = env.step({a: np.array([0.3, 0.0, 0.0]) for a in agents})
    cells = np.array(infos[agents[4]]["obstacles"])
    cells[:2] = [[10.0, 10.0], [11.0, 10.5]]
    infos[agents[4]]["obstacles"] = cells
    infos[agents[4]]["obstacle_mask"] = np.arange(len(cells)) < 2
    (poses, obstacles, ref, nearby), ages, moving = reading(infos, agents, 21, True, monkeypatch)
    (poses0, obstacles0, ref0, nearby0), ages0, moving0 = reading(
        infos, agents, 21, False, monkeypatch
    )
    assert isinstance(obstacles, Ragged) and isinstance(ages, LinkAges)
    np.testing.assert_array_equal(poses, poses0)
    np.testing.assert_array_equal(ref, ref0)
    assert len(obstacles) == len(obstacles0) == 21 and len(obstacles[4]) == 2
    for a, b in zip(obstacles, obstacles0, strict=True):
        np.testing.assert_array_equal(a, b)
    assert list(nearby) == nearby0 and any(nearby0)
    assert list(ages) == ages0 and any(ages0)
    assert moving is None and moving0 is None


def _set(key, value, opened=None):
    """Sets ``row[key] = value(row[key])``, the ``opened`` mask all True first."""

    def corrupt(row):
        if opened is not None:
            row[opened] = np.ones_like(row[opened])
        row[key] = value(row[key])

    return corrupt


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (_set("obstacles", lambda v: np.full_like(v, np.nan), "obstacle_mask"), "obstacles"),
        (_set("obstacle_mask", lambda v: np.full(v.shape, 2, dtype=np.int8)), "obstacle_mask"),
        (_set("nearby_index", lambda v: np.full_like(v, 7), "nearby_mask"), "itself"),
        (_set("neighbour_age", lambda v: v.astype(float)), "neighbour_age"),
    ],
)
def test_a_large_team_still_refuses_bad_infos_naming_the_robot(corrupt, message, monkeypatch):
    env = vform_env.parallel_env("open", num_robots=21, comm_delay=1)
    agents = list(env.possible_agents)
    _, infos = env.reset(seed=0)
    infos = {a: dict(info) for a, info in infos.items()}
    corrupt(infos[agents[7]])
    with pytest.raises(ValueError, match=rf"{agents[7]}.*{message}"):
        reading(infos, agents, 21, True, monkeypatch)
