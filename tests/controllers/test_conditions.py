"""The DMPC under the scenario conditions (issue 12): moving obstacles predicted at constant
velocity in its separation barrier, a message bus driven by the env's channel, and silence
handled by a safe stop — all read from the infos every policy gets."""

from __future__ import annotations

import numpy as np
import pytest

import vform_env
from controllers.config import DMPCConfig
from controllers.cost import cost_and_grad, cost_and_grad_numpy
from controllers.dmpc import MessageBus
from controllers.policy import DMPCPolicy
from controllers.problem import LocalProblem
from vform_env import scenarios
from vform_env.moving import MovingObstacle
from vform_model.formation import FormationSpec


def test_bus_reads_the_message_the_channel_delivered_propagated_by_its_age():
    formation = FormationSpec().build()
    bus = MessageBus(formation, "in", history=3)
    leader, child = formation.leader, formation.children(formation.leader)[0]
    for step in range(6):
        states = np.zeros((6, 3))
        states[:, 0] = step + np.arange(6)  # x = step + h: a recognisable prediction
        bus.publish(leader, step, states)
    # Age 0: the latest; age 2: the one published at step 3, shifted 2 steps to step 5.
    assert bus.receive(child, leader, 5, age=0)[0, 0] == 5
    received = bus.receive(child, leader, 5, age=2)
    assert received[0, 0] == 5 and received[-1, 0] == 3 + 5  # last row repeated
    assert bus.receive(child, leader, 5, age=-1) is None  # nothing arrived yet
    # Older than the sender's history: the receiver's own copy (held at age 2 above).
    for step in range(6, 12):
        bus.publish(leader, step, np.zeros((6, 3)))
    assert bus.message(child, leader, 11, age=8)[0] == 3
    with pytest.raises(ValueError, match="does not receive"):
        bus.receive(leader, child, 5, age=0)


def test_a_moving_disc_costs_like_a_robot_at_the_same_surface_gap():
    config = DMPCConfig()
    H = config.horizon
    anchor = np.zeros((H + 1, 3))
    anchor[:, 0] = np.linspace(0.0, 0.5, H + 1)

    def problem(centre_x, radius_extra):
        other = np.zeros((1, H + 1, 3))
        other[0, :, 0] = centre_x
        return LocalProblem(
            config, np.zeros(3), anchor, others=other, others_radius=np.array([radius_extra])
        )

    # Standing still at the origin: the other's distance is the same at every stage.
    still = np.zeros(3 * H)
    disc = problem(1.5, 0.5)  # a disc 0.5 larger than a robot, 0.5 farther away
    robot = problem(1.0, 0.0)
    sep_disc = cost_and_grad_numpy(still, disc)[2]["separation"]
    sep_robot = cost_and_grad_numpy(still, robot)[2]["separation"]
    assert sep_disc > 0 and np.isclose(sep_disc, sep_robot, rtol=1e-9)
    # Kernel and numpy reference agree, gradient included, on a moving prediction.
    V = np.full(3 * H, 0.2)
    grad, terms = np.empty(3 * H), np.empty(6)
    total = cost_and_grad(V, *disc.arrays(), False, grad, terms, np.empty((0, 0)))
    ref_total, ref_grad, _ = cost_and_grad_numpy(V, disc)
    assert np.isclose(total, ref_total, rtol=1e-10)
    assert np.allclose(grad, ref_grad, rtol=1e-8, atol=1e-10)


def _crossing(delay: float = 24.0):
    """``open`` with a disc crossing the straight run where the V passes (timed to meet it)."""
    base = scenarios.get_scenario("open", 0)
    margin = (base.grid.occupancy.shape[1] - 100) // 2
    x = 30.0 + margin
    disc = MovingObstacle(0.5, 0.4, [[x, 12.0 + margin], [x, 28.0 + margin]], "once", delay)
    return base.with_moving((disc,))


def _drive(env, policy, blind: bool = False) -> tuple[int, float]:
    observations, infos = env.reset(seed=0)
    policy.reset()
    collisions, gap = 0, np.inf
    while env.agents:
        if blind:  # what the DMPC would do without the sensed moving obstacles
            for info in infos.values():
                info["moving_mask"][:] = False
        observations, _, _, _, infos = env.step(policy.act(observations, infos))
        collisions += sum(int(info["collisions"]) for info in infos.values())
        centres = env.moving_obstacle_positions
        distance = np.hypot(*(env.true_poses[:, None, :2] - centres[None]).transpose(2, 0, 1))
        gap = min(gap, float((distance - env.moving_obstacle_radius - 0.3).min()))
    return collisions, gap


@pytest.mark.slow
def test_the_dmpc_gives_way_to_a_disc_crossing_its_path_it_would_hit_blind():
    env = vform_env.parallel_env(_crossing(), max_steps=900)
    policy = DMPCPolicy.from_env(env)
    collisions, gap = _drive(env, policy)
    assert collisions == 0 and gap > 0
    blind_collisions, blind_gap = _drive(env, policy, blind=True)
    assert blind_collisions > 0 and blind_gap < 0


@pytest.mark.parametrize("noise", [False, True])
def test_silent_parents_make_followers_hold_then_stop_safely(noise):
    env = vform_env.parallel_env("open", comm_loss=1.0, max_steps=80, noise=noise)
    config = DMPCConfig()
    policy = DMPCPolicy.from_env(env, config)
    assert policy.channel
    observations, infos = env.reset(seed=0)
    policy.reset()
    start = env.true_poses
    speeds, poses = [], []
    while env.agents:
        observations, _, _, _, infos = env.step(policy.act(observations, infos))
        speeds.append(np.hypot(*env.commands[:, :2].T))
        poses.append(env.true_poses[:, :2])
    speeds, poses = np.array(speeds), np.array(poses)
    followers = [i for i in range(5) if i != env.formation.leader]
    late = slice(config.silence_timeout + 10, None)
    assert speeds[late, env.formation.leader].mean() > 0.4  # the leader flies on its reference
    # Held where the silence found them: without noise at rest up to the solver's tolerance
    # (a creep of 1e-4 map units over the run), with noise within a few noise deviations
    # (the DMPC corrects what it measures, not what is true).
    drift = np.hypot(*(poses[late, followers] - poses[late, followers][0]).transpose(2, 0, 1))
    assert drift.max() < (10 * env.config.sigma_pos if noise else 1e-3)
    if not noise:
        assert speeds[late][:, followers].max() < 1e-3
    moved = np.hypot(*(env.true_poses[followers, :2] - start[followers, :2]).T)
    assert moved.max() < 1.0


def test_an_ideal_channel_changes_nothing_and_delays_are_read_from_the_env():
    ideal = DMPCPolicy.from_env(vform_env.parallel_env("open"))
    assert not ideal.channel
    delayed = DMPCPolicy.from_env(vform_env.parallel_env("open", comm_delay=4))
    assert delayed.channel and delayed.team.bus._history >= 4 + 2


@pytest.mark.slow
def test_paper_over_a_lossy_delayed_channel_reaches_the_goal_without_collision():
    env = vform_env.parallel_env("paper", comm_loss=0.3, comm_delay=2)
    policy = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    policy.reset()
    collisions, old = 0, 0
    while env.agents:
        observations, _, terminations, _, infos = env.step(policy.act(observations, infos))
        collisions += sum(int(info["collisions"]) for info in infos.values())
        old = max(old, max(int(info["neighbour_age"].max()) for info in infos.values()))
    assert old >= 3  # the channel did delay and lose
    assert collisions == 0 and all(terminations.values())
