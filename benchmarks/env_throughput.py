"""Parallel-env steps per second: vform (5 robots, the paper map) beside mpe2's simple_spread.

Both envs get pre-drawn random actions (sampling is not timed), run in interleaved rounds in
the same process, and the median round gives each rate. The last line is a JSON object.

    python benchmarks/env_throughput.py [--steps 3000] [--rounds 5] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time
from importlib.metadata import version

import numpy as np

import vform_env

from _common import emit, parse_args, require_at_least

# mpe2 1.2.0 renamed simple_spread_v3 to simple_spread_v4 (same task, more options); 1.1.x,
# the last release for Python 3.10, only has v3.
try:
    from mpe2 import simple_spread_v4 as simple_spread

    MPE_ENV = "simple_spread_v4"
except ImportError:
    from mpe2 import simple_spread_v3 as simple_spread

    MPE_ENV = "simple_spread_v3"

QUICK = {"steps": 300, "rounds": 1, "warmup": 50}


def _rate(env, actions: list[dict], steps: int) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for k in range(steps):
        env.step(actions[k % len(actions)])
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="steps per round and env")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=200, help="untimed steps per env first")
    args = parse_args(parser, QUICK, argv)
    require_at_least(parser, args, {"--steps": 1, "--rounds": 1, "--warmup": 0})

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
    _rate(ours, our_actions, args.warmup)  # compile the numba kernels, warm caches
    _rate(mpe, mpe_actions, args.warmup)
    vform_rates, mpe_rates = [], []
    for _ in range(args.rounds):
        vform_rates.append(_rate(ours, our_actions, args.steps))
        mpe_rates.append(_rate(mpe, mpe_actions, args.steps))
    vform_rate, mpe_rate = statistics.median(vform_rates), statistics.median(mpe_rates)
    shapes = ours.world.num_obstacle_shapes
    print(
        f"vform  paper map, 5 robots, {ours.grid.occupancy.sum()} occupied cells as {shapes} "
        f"boxes, {ours.config.physics_substeps} substeps: {vform_rate:8.0f} steps/s"
    )
    print(f"mpe2   {MPE_ENV} ({version('mpe2')}), N=5, continuous: {mpe_rate:8.0f} steps/s")
    print(f"ratio  {vform_rate / mpe_rate:.2f}x (goal 10x)")
    return emit(
        {
            "vform_steps_per_s": round(vform_rate, 1),
            "mpe2_steps_per_s": round(mpe_rate, 1),
            "ratio": round(vform_rate / mpe_rate, 3),
            "goal_ratio": 10.0,
            "goal_met": vform_rate / mpe_rate >= 10.0,
            "robots": 5,
            "physics_substeps": ours.config.physics_substeps,
            "rounds": args.rounds,
            "steps_per_round": args.steps,
            "mpe2_env": MPE_ENV,
            "mpe2_version": version("mpe2"),
            "quick": args.quick,
        }
    )


if __name__ == "__main__":
    main()
