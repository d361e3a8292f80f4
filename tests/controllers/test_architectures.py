"""The MPC architectures: the joint cost and its gradient, cmpc as the yardstick on recorded
DMPC problems, Jacobi and flat teams' information pattern and traffic, the policies in
closed loop (conditions included) and by name."""

from __future__ import annotations

import numpy as np
import pytest

import vform_env
from controllers import DMPCConfig
from controllers.architectures import (
    ArchitecturePolicy,
    FlatTeam,
    JacobiTeam,
    LayeredTeam,
    flat_formation,
    make_team,
    traffic_of,
)
from controllers.central import CentralTeam, solve_joint
from controllers.cost import TERM_NAMES, cost_and_grad, cost_numpy
from controllers.dmpc import shift_horizon
from controllers.infos import read_infos, read_moving
from controllers.joint_cost import JointProblem, joint_cost, joint_gauss_newton, joint_rollout
from controllers.joint_kernel import joint_arrays, joint_cost_and_grad, joint_gauss_newton_kernel
from controllers.policy import DMPCPolicy
from controllers.problem import LocalProblem
from vform_env import scenarios
from vform_env.moving import MovingObstacle
from vform_eval.policies import PolicySpec, make_policy
from vform_eval.rollout import record_episode
from vform_model.formation import FormationSpec

CFG = DMPCConfig()
H = CFG.horizon


def random_joint(rng, n=4, config=CFG):
    """A joint problem where every term is active: a chain of anchors, consensus with the
    parent, obstacle cells in each robot's barrier band, robots close enough for the
    separation band, and a fixed other (a moving disc) per robot."""
    z0 = np.zeros((n, 3))
    z0[:, 0] = 1.2 * np.arange(n) + rng.normal(0, 0.05, n)
    z0[:, 1] = rng.normal(0, 0.05, n)
    z0[:, 2] = rng.normal(0, 0.3, n)
    parent = np.arange(-1, n - 1)
    reference = np.cumsum(rng.normal(0, 0.1, (H + 1, 3)), axis=0) + z0[0]
    problems, consensus, separation = [], [], []
    for i in range(n):
        angle = rng.uniform(0, 2 * np.pi, 12)
        radius = rng.uniform(2.85, 3.65, 12)
        cells = z0[i, :2] + np.stack((np.cos(angle), np.sin(angle)), 1) * radius[:, None]
        disc = np.zeros((1, H + 1, 3))
        disc[0, :, :2] = z0[i, :2] + [0.3, 1.6] + 0.05 * np.arange(H + 1)[:, None]
        anchor = reference if i == 0 else np.tile(z0[i - 1], (H + 1, 1))
        neighbours = [] if i == 0 else [i - 1]
        problems.append(
            LocalProblem(
                config,
                z0[i],
                anchor,
                np.zeros(2) if i == 0 else rng.normal(0, 1.0, 2),
                bool(i != 2),  # one robot without a formation term (paper-literal layer)
                np.zeros((len(neighbours), H + 1, 3)),
                rng.uniform(1.0, 2.0, len(neighbours)),
                cells,
                disc,
                np.array([0.2]),
            )
        )
        consensus.append(neighbours)
        separation.append([j for j in (i - 1, i + 1) if 0 <= j < n])
    return JointProblem.from_local(problems, parent, consensus, separation), problems


def test_joint_cost_is_the_sum_of_the_local_costs_on_the_joint_rollout():
    rng = np.random.default_rng(0)
    joint, problems = random_joint(rng)
    V = rng.normal(0, 0.4, (joint.num_robots, H, 3))
    z = joint_rollout(joint.z0, V, CFG.dt)
    for smooth in (False, True):
        total, _, terms = joint_cost(V, joint, smooth)
        for i, p in enumerate(problems):
            seen = [j for j in (i - 1, i + 1) if 0 <= j < joint.num_robots]
            local = LocalProblem(
                CFG,
                p.z0,
                p.anchor if i == 0 else z[i - 1],
                p.offset,
                p.track,
                z[[i - 1]] if i else None,
                p.neighbour_distance,
                p.obstacles,
                np.concatenate((p.others, z[seen])),
                np.concatenate((p.others_radius, np.zeros(len(seen)))),
            )
            value, named = cost_numpy(V[i], local, smooth)
            np.testing.assert_allclose(terms[i], [named[k] for k in TERM_NAMES], rtol=1e-12)
        assert terms[:, [0, 1, 2, 5]].min(axis=0).max() > 0  # the coupled terms are active
        np.testing.assert_allclose(total, terms.sum(), rtol=1e-14)


@pytest.mark.parametrize("smooth", [False, True])
def test_joint_gradient_with_its_cross_terms_matches_finite_differences(smooth):
    rng = np.random.default_rng(1)
    joint, _ = random_joint(rng)
    V = rng.normal(0, 0.3, joint.num_robots * H * 3)
    _, grad, _ = joint_cost(V, joint, smooth)
    fd = np.empty_like(V)
    for k in range(V.size):
        step = np.zeros_like(V)
        step[k] = 1e-6
        fd[k] = (
            joint_cost(V + step, joint, smooth)[0] - joint_cost(V - step, joint, smooth)[0]
        ) / 2e-6
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())
    # The cross terms matter: a robot's gradient is not its local problem's alone.
    own = V.reshape(joint.num_robots, H, 3).copy()
    own[1:] = 0.0
    assert np.abs(joint_cost(own.ravel(), joint, smooth)[1].reshape(-1, 3 * H)[1]).max() > 1e-3
    # The compiled kernel is the same function.
    g, terms = np.empty_like(V), np.empty((joint.num_robots, 6))
    f = joint_cost_and_grad(V, *joint_arrays(joint), smooth, g, terms)
    total, _, ref_terms = joint_cost(V, joint, smooth)
    np.testing.assert_allclose(f, total, rtol=1e-12)
    np.testing.assert_allclose(terms, ref_terms, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g, grad, rtol=1e-10, atol=1e-10 * np.abs(grad).max())


def test_joint_gauss_newton_model():
    rng = np.random.default_rng(2)
    joint, problems = random_joint(rng)
    V = rng.normal(0, 0.3, joint.num_robots * H * 3)
    model = joint_gauss_newton(V, joint)
    compiled = np.empty_like(model)
    joint_gauss_newton_kernel(V, *joint_arrays(joint), compiled)
    np.testing.assert_allclose(compiled, model, rtol=1e-10, atol=1e-10 * np.abs(model).max())
    np.testing.assert_allclose(model, model.T)
    assert np.linalg.eigvalsh(model).min() > 0
    assert np.abs(model[: 3 * H, 3 * H : 6 * H]).max() > 0  # coupled robots' cross block
    # One robot alone: exactly the local solver's Gauss-Newton model.
    alone = JointProblem.from_local(problems[:1], [-1], [[]], [[]])
    hess = np.empty((3 * H, 3 * H))
    cost_and_grad(V[: 3 * H], *problems[0].arrays(), True, np.empty(3 * H), np.empty(6), hess)
    np.testing.assert_allclose(joint_gauss_newton(V[: 3 * H], alone), hess, rtol=1e-12, atol=1e-12)


def _plans(predictions, dt):
    """The commands whose rollout the predictions are (eq. 12 inverted)."""
    d = np.diff(predictions, axis=1) / dt
    c, s = np.cos(predictions[:, :-1, 2]), np.sin(predictions[:, :-1, 2])
    return np.stack((c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]), -1)


def test_cmpc_is_no_worse_than_the_distributed_solutions_on_recorded_problems():
    """On the problems a DMPC run on `paper` met (poses, cells, nearby robots), the joint
    solve, warm-started where the DMPC robots were, reaches a joint cost no higher than the
    distributed robots' plans evaluated jointly."""
    env = vform_env.parallel_env("paper", max_steps=610)
    policy = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    policy.reset()
    cfg, formation = policy.team.config, policy.team.formation
    central = CentralTeam(formation, cfg)
    previous, results = None, []
    for step in range(610):
        poses, obstacles, reference, nearby = read_infos(
            infos, policy.agents, policy.index, formation.leader, cfg.horizon
        )
        moving = read_moving([infos[a] for a in policy.agents], policy.agents)
        actions = policy.act(observations, infos)
        plans = _plans(policy.last_report.predictions, cfg.dt)
        if step in (100, 300, 400, 500, 600):
            problem = central.problem(poses, obstacles, reference, nearby, moving)
            distributed = joint_cost(plans, problem)[0]
            result, _ = solve_joint(problem, np.stack([shift_horizon(p) for p in previous]))
            assert result.success
            results.append((distributed, result.cost, np.sum(problem.obstacles[..., 0] < 1e8)))
        previous = plans
        observations, _, _, _, infos = env.step(actions)
    for distributed, central_cost, _ in results:
        assert central_cost <= distributed * (1 + 1e-9)
    assert any(cells > 0 for *_, cells in results)  # among obstacles, not only in the open
    assert sum(c for _, c, _ in results) < 0.95 * sum(d for d, _, _ in results)


def _inputs(n=5):
    formation = FormationSpec(num_robots=n).build()
    reference = np.zeros((H + 1, 3))
    reference[:, 0] = 0.1 * np.arange(H + 1)
    poses = formation.slot_poses(reference[0])
    return formation, poses, [np.zeros((0, 2))] * n, reference


def test_jacobi_robots_solve_on_last_steps_messages_layered_on_this_steps():
    formation, poses, cells, reference = _inputs()
    other = reference.copy()
    other[:, 1] += 0.3  # a leader reference that changes the leader's plan now
    followers = [i for i in range(5) if i != formation.leader]
    for cls, coupled in ((JacobiTeam, False), (LayeredTeam, True), (FlatTeam, True)):
        runs = []
        for last in (reference, other):
            team = cls(formation, CFG)
            team.step(poses, cells, reference)
            runs.append(team.step(poses, cells, last).commands)
        assert not np.allclose(runs[0][formation.leader], runs[1][formation.leader])
        assert np.allclose(runs[0][followers], runs[1][followers]) != coupled, cls.__name__


def test_flat_formation_and_every_architectures_traffic():
    formation = FormationSpec(num_robots=11).build()
    flat = flat_formation(formation)
    lead = formation.leader
    assert flat.parent[lead] == -1 and set(flat.parent[np.arange(11) != lead]) == {lead}
    for i in range(11):
        np.testing.assert_allclose(flat.relative_offset(i), formation.offsets[i])
        assert flat.neighbours(i) == ([] if i == lead else [lead])
    times = np.arange(1.0, 12.0)
    expected = {
        "dmpc": (10, 5, 6, sum(times[layer].max() for layer in formation.layers())),
        "dmpc-jacobi": (10, 1, 1, times.max()),
        "dmpc-flat": (10, 1, 2, times[lead] + np.delete(times, lead).max()),
        "cmpc": (20, 2, 1, times.max()),
    }
    for name, counts in expected.items():
        assert make_team(name, formation, CFG).traffic(times) == pytest.approx(counts), name


def test_the_layered_architecture_policy_is_the_dmpc_policy():
    env = vform_env.parallel_env("paper", max_steps=30)
    ours, theirs = ArchitecturePolicy.from_env(env, "dmpc"), DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=3)
    ours.reset()
    theirs.reset()
    while env.agents:
        a, b = ours.act(observations, infos), theirs.act(observations, infos)
        for agent in a:
            np.testing.assert_array_equal(a[agent], b[agent])
        observations, _, _, _, infos = env.step(a)
    assert traffic_of(ours) == pytest.approx(
        {
            "messages_per_step": 4,
            "rounds_per_step": 2,
            "phases_per_step": 3,
            "latency_per_step_s": ours.stats.latency.mean,
        }
    )
    assert traffic_of(theirs)["rounds_per_step"] == 2


@pytest.mark.parametrize("name", ["dmpc-jacobi", "dmpc-flat", "cmpc"])
def test_architectures_take_the_scenario_conditions(name):
    """Moving discs, a lossy delayed channel and a robot failing, all in one short run: no
    error, finite commands, the V re-formed for the survivors."""
    base = scenarios.get_scenario("open", 0)
    x, y, _ = vform_env.parallel_env(base).reference.poses[0]
    disc = MovingObstacle(0.5, 0.3, [[x + 3.5, y - 3.0], [x + 3.5, y + 3.0]])
    env = vform_env.parallel_env(
        base.with_moving((disc,)),
        max_steps=40,
        comm_delay=2,
        comm_loss=0.3,
        failures=("robot_1@1.5:stop",),
    )
    policy = make_policy(name, env)
    assert isinstance(policy, ArchitecturePolicy) and policy.architecture == name
    observations, infos = env.reset(seed=0)
    policy.reset()
    sensed = 0
    while env.agents:
        sensed += sum(int(np.any(info["moving_mask"])) for info in infos.values())
        actions = policy.act(observations, infos)
        assert all(np.all(np.isfinite(a)) for a in actions.values())
        observations, _, _, _, infos = env.step(actions)
    assert policy.team.formation.num_robots == 4 and len(policy.last_report.commands) == 4
    assert sensed > 0 and policy.stats.fallbacks["stopped"] == 0
    assert traffic_of(policy)["messages_per_step"] > 0


def test_names_and_options():
    assert PolicySpec.parse("cmpc").kind == "dmpc"
    assert PolicySpec.parse("dmpc-flat").architecture == "dmpc-flat"
    assert PolicySpec.parse("dmpc").architecture == "dmpc"
    with pytest.raises(ValueError, match="cmpc takes no path"):
        PolicySpec.parse("cmpc:x")
    with pytest.raises(ValueError, match="dmpc-jacobi, dmpc-flat, cmpc"):
        PolicySpec.parse("dmpc-gauss")
    env = vform_env.parallel_env("open", max_steps=5)
    assert type(make_policy("dmpc", env)) is DMPCPolicy
    policy = make_policy("dmpc-jacobi", env, dmpc={"separation_weight": 30.0})
    assert policy.team.config.separation_weight == 30.0
    with pytest.raises(ValueError, match="unknown architecture"):
        ArchitecturePolicy.from_env(env, "dmpc-gauss")


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["open", "paper"])
@pytest.mark.parametrize("name", ["dmpc-jacobi", "dmpc-flat"])
def test_jacobi_and_flat_reach_the_goal_without_collision(scenario, name):
    env = vform_env.parallel_env(scenario)
    metrics = record_episode(env, make_policy(name, env), seed=0).metrics()
    assert metrics["goal_reached"] and metrics["collisions"] == 0
