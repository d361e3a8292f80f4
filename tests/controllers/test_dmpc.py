"""The distributed layer and the policy, open and closed loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import vform_env
from controllers.config import DMPCConfig
from controllers.cost import TERM_NAMES, cost_and_grad
from controllers.dmpc import DMPCTeam, MessageBus, shift_horizon
from controllers.local import solve_local
from controllers.policy import SHARED_WITH_ENV, DMPCPolicy
from controllers.sqp import STATUS_NAMES, SolveResult, minimize_box
from vform_env.config import EnvConfig
from vform_eval.rollout import record_episode
from vform_eval.tables import role_names
from vform_model.formation import FormationSpec

# The paper's Table 2 average position errors, by role.
PAPER_AVG_POS_ERROR = {"Leader": 0.4284, "F1": 0.2064, "F2": 0.2941, "F3": 0.5606, "F4": 0.3350}


def run(scenario="paper", seed=0, config=None, solver=solve_local, **overrides):
    env = vform_env.parallel_env(scenario, **overrides)
    policy = DMPCPolicy.from_env(env, config, solver=solver)
    record = record_episode(env, policy, seed=seed)
    return env, policy, record, record.metrics()


def test_bus_delivers_only_along_the_topology_and_aligns_old_messages():
    formation = FormationSpec(5).build()
    bus = MessageBus(formation, "in")
    states = np.arange(18, dtype=float).reshape(6, 3)
    bus.publish(2, step=3, states=states)
    assert bus.receive(1, 2, step=3) is states
    assert np.array_equal(bus.receive(3, 2, step=4), shift_horizon(states))
    assert bus.receive(0, 1, step=3) is None  # robot_1 has not published yet
    with pytest.raises(ValueError, match="does not receive from"):
        bus.receive(0, 2, step=3)  # robot_0 hears only robot_1
    with pytest.raises(ValueError, match="does not receive from"):
        bus.receive(2, 1, step=3)  # the leader hears nobody in "in" mode
    assert MessageBus(formation, "undirected").receive(2, 1, step=0) is None


@pytest.mark.parametrize("rows", [5, 6])  # a plan (H, 3) and a prediction (H + 1, 3)
def test_shift_horizon_drops_the_first_row_and_repeats_the_last(rows):
    sequence = np.arange(3.0 * rows).reshape(rows, 3)
    shifted = shift_horizon(sequence)
    np.testing.assert_array_equal(shifted[:-1], sequence[1:])
    np.testing.assert_array_equal(shifted[-1], sequence[-1])
    assert shifted.shape == sequence.shape and sequence[0, 0] == 0.0  # input untouched


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((0, 3)), np.zeros((2, 3, 1))])
def test_shift_horizon_refuses_what_is_not_a_sequence_of_rows(bad):
    with pytest.raises(ValueError, match=r"sequence must have shape \(n, m\) with n >= 1"):
        shift_horizon(bad)


def test_team_updates_layer_by_layer_from_the_leader():
    formation = FormationSpec(7).build()
    team = DMPCTeam(formation)
    assert team.order[0] == formation.leader
    layers = formation.layer[team.order]
    assert np.all(np.diff(layers) >= 0)


@pytest.fixture(scope="module")
def paper_run():
    return run("paper", seed=0, noise=True)


def test_paper_closed_loop_reaches_the_goal_without_collisions(paper_run):
    env, policy, record, metrics = paper_run
    assert env.noise
    assert metrics["goal_reached"] and record.terminated
    assert metrics["collisions"] == 0
    assert metrics["min_clearance"] > 0
    # Every robot ends in its slot at the goal.
    final = np.hypot(*(record.poses[-1, :, :2] - record.targets[-1, :, :2]).T)
    assert np.all(final <= env.config.slot_tolerance)
    assert np.hypot(*(record.poses[-1, env.formation.leader, :2] - record.goal)) <= 0.5
    assert policy.stats.fallbacks == {"shifted": 0, "stopped": 0}


def test_paper_closed_loop_errors_are_below_the_papers_table_2(paper_run):
    env, _, record, metrics = paper_run
    roles = role_names(record.layer, record.branch)
    for agent, role in zip(record.agents, roles, strict=True):
        assert metrics["robots"][agent]["pos_error"]["avg"] < PAPER_AVG_POS_ERROR[role], (
            agent,
            role,
        )


def test_paper_run_records_solver_statistics(paper_run):
    _, policy, record, metrics = paper_run
    assert record.solve_time.shape == record.collisions.shape
    assert np.all(record.solve_time > 0) and np.all(record.iterations >= 1)
    assert metrics["solver"]["max_solve_s"] >= metrics["solver"]["mean_solve_s"] > 0
    steps = len(record.t) - 1
    assert policy.stats.steps == steps and policy.stats.solve_time.count == steps * 5
    assert sum(policy.stats.status.values()) == steps * 5
    assert set(policy.stats.status) <= set(STATUS_NAMES) - {"error"}
    assert policy.stats.last_error is None
    # The running statistics are Table 3 of the recorded per-step arrays (our arithmetic
    # against numpy's over the same samples: rounding only).
    table3 = policy.stats.table3()
    assert table3["peak_step"] == metrics["solver"]["peak_step"]
    for key, value in metrics["solver"].items():
        assert table3[key] == pytest.approx(value, rel=1e-9), key
    assert policy.stats.iterations.mean == pytest.approx(record.iterations.mean(), rel=1e-9)


@pytest.mark.parametrize(("scenario", "n"), [("paper", 3), ("paper", 4), ("open", 9)])
def test_other_team_sizes(scenario, n):
    env, _, record, metrics = run(scenario, num_robots=n)
    assert len(record.agents) == n
    assert metrics["goal_reached"] and metrics["collisions"] == 0


def test_forced_solver_failures_are_survived_and_counted():
    calls = {"count": 0}
    order = [2, 1, 3, 0, 4]  # Gauss-Seidel: the leader, then layer 1, then layer 2

    def flaky(problem, config, warm):
        calls["count"] += 1
        step, position = divmod(calls["count"] - 1, 5)
        robot = order[position]
        if robot == 1 and 20 <= step < 23:  # three failures in a row: shifted plans suffice
            return SolveResult(warm, float("nan"), 0, "error", 0.0, False)
        if robot == 3 and 40 <= step < 50:  # longer than the horizon: the robot stops
            raise ArithmeticError("forced failure")
        return solve_local(problem, config, warm)

    env, policy, record, metrics = run("open", solver=flaky, max_steps=80)
    assert policy.team.order == order
    assert len(record.t) == 81  # the loop never stopped
    assert policy.stats.fallbacks["shifted"] == 3 + 4
    assert policy.stats.fallbacks["stopped"] == 10 - 4
    assert policy.stats.status["error"] == 3 + 10
    assert policy.stats.last_error == (49, 3, "error: forced failure")
    stopped_steps = [k for k in range(40, 50) if np.allclose(record.commands[k, 3], 0.0)]
    assert len(stopped_steps) == 6
    assert metrics["collisions"] == 0


def test_policy_checks_that_it_fits_the_env():
    env = vform_env.parallel_env("open")
    with pytest.raises(ValueError, match="dt"):
        DMPCPolicy.from_env(env, DMPCConfig(dt=0.05), warm=False)
    with pytest.raises(ValueError, match="reference_horizon"):
        DMPCPolicy.from_env(env, DMPCConfig(horizon=8), warm=False)
    with pytest.raises(ValueError, match=r"v_max=2\.0 must be <= the env"):
        DMPCPolicy.from_env(env, DMPCConfig(v_max=2.0), warm=False)
    longer = vform_env.parallel_env("open", reference_horizon=8)
    assert DMPCPolicy.from_env(longer, DMPCConfig(horizon=8), warm=False).team.config.horizon == 8


@pytest.mark.parametrize("solver", ["slsqp", "slsqp-fd"])
def test_scipy_backends_drive_the_same_loop(solver):
    solved = []

    def recording(problem, config, warm):
        result = solve_local(problem, config, warm)
        solved.append((problem, np.array(warm), result))
        return result

    config = DMPCConfig(solver=solver)
    env, policy, record, metrics = run("open", config=config, solver=recording, max_steps=15)
    assert metrics["collisions"] == 0
    assert np.all(record.solve_time > 0)
    # Same problem as our SQP's, judged by cost rather than by the trajectory our SQP happens
    # to drive: every 5-iteration SciPy solve is a descent from its warm start, and lands
    # near the optimum (the median relative gap is 0.4% on this run; the warm starts' 180%).
    converged = config.replace(
        solver="sqp", hessian="gauss-newton", max_iterations=200, optimality_tolerance=1e-8
    )
    lower, upper = config.bounds()
    grad, terms, none = np.empty(3 * config.horizon), np.empty(len(TERM_NAMES)), np.empty((0, 0))
    gaps = []
    for problem, warm, result in solved:
        start = np.ascontiguousarray(np.clip(warm.ravel(), lower, upper))
        warm_cost = cost_and_grad(start, *problem.arrays(), False, grad, terms, none)
        assert result.success and result.cost <= warm_cost * (1 + 1e-12)
        optimum = min(solve_local(problem, converged, warm).cost, result.cost)
        gaps.append((result.cost - optimum) / max(abs(optimum), 1e-12))
    assert len(gaps) == 15 * 5 and np.median(gaps) < 0.01


def test_paper_literal_switches_run():
    config = DMPCConfig(second_layer_formation="none", consensus_neighbours="undirected")
    env, policy, record, metrics = run("open", config=config, max_steps=60)
    tracks = [robot.track for robot in policy.team.robots]
    assert tracks == [False, True, True, True, False]  # second-layer robots: no J_form
    assert metrics["collisions"] == 0


def test_sqp_is_near_scipys_converged_optimum_on_recorded_closed_loop_problems():
    recorded = []

    def recording(problem, config, warm):
        result = solve_local(problem, config, warm)
        recorded.append((problem, np.array(warm), result.cost))
        return result

    # 500 steps of the paper run: free tracking and the first extra obstacle.
    run("paper", solver=recording, max_steps=500)
    sample = recorded[::25]
    config = DMPCConfig()
    lower, upper = config.bounds()
    gaps = []
    for problem, warm, cost in sample:
        args = problem.arrays()
        grad, terms, none = (
            np.empty(3 * config.horizon),
            np.empty(len(TERM_NAMES)),
            np.empty((0, 0)),
        )

        def fun(v, args=args, grad=grad, terms=terms, none=none):
            return cost_and_grad(
                np.ascontiguousarray(v), *args, False, grad, terms, none
            ), grad.copy()

        best = minimize_box(
            fun, warm, lower, upper, method="slsqp", max_iterations=500, slsqp_ftol=1e-14
        )
        optimum = min(fun(best.x.ravel())[0], cost)
        gaps.append((cost - optimum) / max(abs(optimum), 1e-12))
    assert len(gaps) >= 80
    assert np.median(gaps) < 0.005


def test_team_rejects_a_separation_zone_wider_than_the_formation():
    formation = FormationSpec(5, spacing=1.2).build()
    with pytest.raises(ValueError, match="separation_safety_radius"):
        DMPCTeam(formation)
    assert DMPCTeam(formation, DMPCConfig(separation_weight=0.0)).config.separation_weight == 0


@pytest.mark.parametrize(
    ("dmpc", "name"),
    [
        ({"obstacle_filter_radius": 8.0}, "obstacle_filter_radius"),
        ({"max_obstacles": 80}, "max_obstacles"),
        ({"dt": 0.05}, "dt"),
        ({"v_max": 1.5}, "v_max"),
    ],
)
def test_policy_rejects_sensing_or_bounds_the_env_does_not_provide(dmpc, name):
    env = vform_env.parallel_env("open")
    with pytest.raises(ValueError, match=f"DMPCConfig.{name}=.* the env's {name}="):
        DMPCPolicy.from_env(env, DMPCConfig(**dmpc), warm=False)


def test_shared_quantities_have_one_name_in_both_configs():
    # The same quantity under the same name: a value set for the env (--set) is the value
    # the controller is checked against (--dmpc), with no table of aliases between them.
    env_fields = set(EnvConfig.field_names())
    dmpc_fields = {f.name for f in dataclasses.fields(DMPCConfig)}
    assert set(SHARED_WITH_ENV) <= env_fields & dmpc_fields
    assert {"obstacle_radius", "safety_radius"} <= env_fields & dmpc_fields
    env = vform_env.parallel_env("open", obstacle_filter_radius=8.0, max_obstacles=80)
    DMPCPolicy.from_env(env, DMPCConfig(obstacle_filter_radius=8.0, max_obstacles=80), warm=False)
