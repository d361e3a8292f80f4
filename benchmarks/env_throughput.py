"""Env steps per second, each vform env beside its peer, in interleaved rounds.

1. Parallel env: vform (5 robots, the paper map) beside mpe2's ``simple_spread`` (N = 5,
   continuous); goal 15x. Beside them, two parts of vform's step alone: building the
   parallel API's outputs (fresh arrays of the per-step info keys, the per-agent dicts) and
   the physics (one control step of the world under the same actions). A step that did
   both and nothing else would run at the "floor" rate: the ceiling of any step that keeps
   them.
2. Vector env: :class:`vform_env.VectorVFormationEnv` (64 envs of the paper map, 5 robots)
   beside VMAS ``navigation`` (5 agents, 64 envs, CPU, one torch thread); env-steps/s (one
   env-step = one step of one env), goal 2x.

Every env gets pre-drawn random actions (sampling is not timed), contenders run in
interleaved rounds in the same process and the median round gives each rate. The last line
is a JSON object.

    python benchmarks/env_throughput.py [--steps 3000] [--rounds 5] [--batch 64]
                                        [--vector-steps 200] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time
from importlib.metadata import version

import numpy as np
import torch
import vmas

import vform_env
from vform_env.infos import STEP_KEYS
from vform_env.vector import VectorVFormationEnv

from _common import emit, parse_args, require_at_least

# mpe2 1.2.0 renamed simple_spread_v3 to simple_spread_v4 (same task, more options); 1.1.x,
# the last release for Python 3.10, only has v3.
try:
    from mpe2 import simple_spread_v4 as simple_spread

    MPE_ENV = "simple_spread_v4"
except ImportError:
    from mpe2 import simple_spread_v3 as simple_spread

    MPE_ENV = "simple_spread_v3"

QUICK = {"steps": 300, "rounds": 1, "warmup": 50, "vector_steps": 20}
PARALLEL_GOAL = 15.0  # x mpe2 simple_spread
VECTOR_GOAL = 2.0  # x VMAS navigation


def _rate(env, actions: list[dict], steps: int) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for k in range(steps):
        env.step(actions[k % len(actions)])
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - start)


def _output_rate(env, steps: int) -> float:
    """Steps/s of a step that did nothing but build ``env``'s outputs as ``step`` returns
    them: fresh ``(N, ...)`` arrays of every per-step info key, handed out with the constant
    ones as per-agent dicts, and the observation, reward, termination and truncation dicts
    (its InfoBuilder, read here)."""
    builder, names = env._info_builder, env.possible_agents
    observations = np.zeros((len(names), env.obs_size), dtype=np.float32)
    reward = np.zeros(len(names))
    start = time.perf_counter()
    for _ in range(steps):
        builder.dicts(names, builder.allocate_step(), *env._reference_rows(), 0.0)
        dict(zip(names, observations.copy(), strict=True))
        dict(zip(names, reward.tolist(), strict=True))
        dict.fromkeys(names, False), dict.fromkeys(names, False)
    return steps / (time.perf_counter() - start)


def _physics_rate(env, actions: list[dict], steps: int) -> float:
    """Steps/s of the physics alone: the env's world advanced one control step (its
    substeps, contacts counted) under the same actions, clipped, and its poses read back,
    from the same start as :func:`_rate`'s (``env`` reset with seed 0)."""
    env.reset(seed=0)
    world, names = env.world, env.possible_agents
    low, high = env._spaces.action_low, env._spaces.action_high
    commands = [np.clip(np.array([a[n] for n in names], dtype=float), low, high) for a in actions]
    poses = world.poses
    start = time.perf_counter()
    for k in range(steps):
        world.advance(commands[k % len(commands)], poses[:, 2])
        poses = world.poses
    return steps / (time.perf_counter() - start)


def _vector_rate(step, actions: list, steps: int, batch: int) -> float:
    start = time.perf_counter()
    for k in range(steps):
        step(actions[k % len(actions)])
    return steps * batch / (time.perf_counter() - start)


def vector_rates(args) -> dict:
    """Env-steps/s of the vector env and of VMAS navigation, interleaved rounds, medians."""
    b, n = args.batch, 5
    ours = VectorVFormationEnv("paper", num_envs=b, copy=False, max_steps=10**6)
    ours.reset(seed=0)
    rng = np.random.default_rng(1)
    high = ours.single_action_space.high
    our_actions = [rng.uniform(-high, high, (b, n, 3)) for _ in range(50)]
    peer = vmas.make_env(
        "navigation", num_envs=b, device="cpu", continuous_actions=True, n_agents=n, seed=0
    )
    peer.reset()
    generator = torch.Generator().manual_seed(1)
    peer_actions = [
        [torch.rand(b, 2, generator=generator) * 2 - 1 for _ in peer.agents] for _ in range(50)
    ]
    warm = max(1, args.warmup // 10)
    _vector_rate(ours.step, our_actions, warm, b)
    _vector_rate(peer.step, peer_actions, warm, b)
    mine, theirs = [], []
    for _ in range(args.rounds):
        mine.append(_vector_rate(ours.step, our_actions, args.vector_steps, b))
        theirs.append(_vector_rate(peer.step, peer_actions, args.vector_steps, b))
    rate, peer_rate = statistics.median(mine), statistics.median(theirs)
    ratio = rate / peer_rate
    print(f"vform  vector env, {b} envs x {n} robots (paper map): {rate:8.0f} env-steps/s")
    print(f"vmas   navigation, {b} envs x {n} agents, CPU, 1 torch thread: {peer_rate:8.0f}")
    print(f"ratio  {ratio:.2f}x (goal {VECTOR_GOAL:g}x)")
    return {
        "vector_env_steps_per_s": round(rate, 1),
        "vmas_env_steps_per_s": round(peer_rate, 1),
        "vector_ratio": round(ratio, 3),
        "vector_goal_ratio": VECTOR_GOAL,
        "vector_goal_met": ratio >= VECTOR_GOAL,
        "vector_batch": b,
        "vector_steps_per_round": args.vector_steps,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="steps per round and env")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=200, help="untimed steps per env first")
    parser.add_argument("--batch", type=int, default=64, help="envs of each vector env")
    parser.add_argument("--vector-steps", type=int, default=200, help="vector steps per round")
    args = parse_args(parser, QUICK, argv)
    require_at_least(
        parser,
        args,
        {"--steps": 1, "--rounds": 1, "--warmup": 0, "--batch": 1, "--vector-steps": 1},
    )
    # VMAS runs on torch: one thread, as the peer is specified (and fair on 2 cores).
    torch.set_num_threads(1)

    rng = np.random.default_rng(0)
    # Long enough that no timed round is cut by a truncation reset (the env caps max_steps).
    horizon = max(args.steps, args.warmup) + 1
    ours = vform_env.parallel_env("paper", num_robots=5, max_steps=horizon)
    ours.reset(seed=0)
    high = ours.action_space("robot_0").high
    our_actions = [
        {a: rng.uniform(-high, high).astype(np.float32) for a in ours.possible_agents}
        for _ in range(500)
    ]
    mpe = simple_spread.parallel_env(N=5, continuous_actions=True, max_cycles=horizon)
    mpe.reset(seed=0)
    mpe_actions = [
        {a: rng.uniform(0, 1, mpe.action_space(a).shape).astype(np.float32) for a in mpe.agents}
        for _ in range(500)
    ]
    # The physics alone runs on an env of its own: advancing ``ours``'s world outside its
    # steps would leave the env out of step with it.
    physics = vform_env.parallel_env("paper", num_robots=5, max_steps=horizon)
    physics.reset(seed=0)
    _rate(ours, our_actions, args.warmup)  # compile the numba kernels, warm caches
    _rate(mpe, mpe_actions, args.warmup)
    _output_rate(ours, args.warmup)
    _physics_rate(physics, our_actions, args.warmup)
    vform_rates, mpe_rates, output_rates, physics_rates = [], [], [], []
    for _ in range(args.rounds):
        vform_rates.append(_rate(ours, our_actions, args.steps))
        mpe_rates.append(_rate(mpe, mpe_actions, args.steps))
        output_rates.append(_output_rate(ours, args.steps))
        physics_rates.append(_physics_rate(physics, our_actions, args.steps))
    vform_rate, mpe_rate = statistics.median(vform_rates), statistics.median(mpe_rates)
    output_rate = statistics.median(output_rates)
    physics_rate = statistics.median(physics_rates)
    # A step that did only these two things: the ceiling of any step that keeps both.
    floor_rate = 1.0 / (1.0 / output_rate + 1.0 / physics_rate)
    shapes = ours.world.num_obstacle_shapes
    print(
        f"vform  paper map, 5 robots, {ours.grid.occupancy.sum()} occupied cells as {shapes} "
        f"boxes, {ours.config.physics_substeps} substeps: {vform_rate:8.0f} steps/s"
    )
    print(f"mpe2   {MPE_ENV} ({version('mpe2')}), N=5, continuous: {mpe_rate:8.0f} steps/s")
    print(f"ratio  {vform_rate / mpe_rate:.2f}x (goal {PARALLEL_GOAL:g}x)")
    print(
        f"parts  the outputs alone (fresh infos of {len(STEP_KEYS)} of "
        f"{len(ours._info_builder.layout)} keys, per-agent dicts): {output_rate:8.0f} steps/s; "
        f"the physics alone: {physics_rate:8.0f} steps/s"
    )
    print(
        f"floor  both, nothing else: {floor_rate:8.0f} steps/s = {floor_rate / mpe_rate:.1f}x "
        "mpe2, the ceiling of a step that keeps them"
    )
    # Per step [us]: what the goal allows, what the two parts take, what the rest takes.
    budget_us = 1e6 / (PARALLEL_GOAL * mpe_rate)
    parts_us, rest_us = 1e6 / floor_rate, 1e6 / vform_rate - 1e6 / floor_rate
    print(
        f"budget {budget_us:.0f} us per step at {PARALLEL_GOAL:g}x: outputs and physics take "
        f"{parts_us:.0f} us, the rest of the step (checks, sensing, rewards, termination) "
        f"{rest_us:.0f} us"
    )
    vector = vector_rates(args)
    return emit(
        {
            "vform_steps_per_s": round(vform_rate, 1),
            "mpe2_steps_per_s": round(mpe_rate, 1),
            "ratio": round(vform_rate / mpe_rate, 3),
            "goal_ratio": PARALLEL_GOAL,
            "goal_met": vform_rate / mpe_rate >= PARALLEL_GOAL,
            "output_only_steps_per_s": round(output_rate, 1),
            "output_only_ratio": round(output_rate / mpe_rate, 3),
            "physics_only_steps_per_s": round(physics_rate, 1),
            "outputs_and_physics_steps_per_s": round(floor_rate, 1),
            "outputs_and_physics_ratio": round(floor_rate / mpe_rate, 3),
            "goal_step_budget_us": round(budget_us, 2),
            "outputs_and_physics_us": round(parts_us, 2),
            "rest_of_step_us": round(rest_us, 2),
            **vector,
            "robots": 5,
            "physics_substeps": ours.config.physics_substeps,
            "rounds": args.rounds,
            "steps_per_round": args.steps,
            "mpe2_env": MPE_ENV,
            "mpe2_version": version("mpe2"),
            "vmas_version": version("vmas"),
            "quick": args.quick,
        }
    )


if __name__ == "__main__":
    main()
