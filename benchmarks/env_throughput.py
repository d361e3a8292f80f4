"""Parallel-env steps per second: vform (5 robots, the paper map) beside mpe2's simple_spread.

Both envs get pre-drawn random actions (sampling is not timed), run in interleaved rounds in
the same process, and the median round gives each rate. The last line is a JSON object.

    python benchmarks/env_throughput.py [--steps 3000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

import vform_env


def _rate(env, actions: list[dict], steps: int) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for k in range(steps):
        env.step(actions[k % len(actions)])
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="steps per round and env")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()

    from mpe2 import simple_spread_v3  # the `bench` extra

    rng = np.random.default_rng(0)
    ours = vform_env.parallel_env("paper", num_robots=5, max_steps=10**9)
    ours.reset(seed=0)
    high = ours.action_space("robot_0").high
    our_actions = [
        {a: rng.uniform(-high, high).astype(np.float32) for a in ours.possible_agents}
        for _ in range(500)
    ]
    mpe = simple_spread_v3.parallel_env(N=5, continuous_actions=True, max_cycles=10**9)
    mpe.reset(seed=0)
    mpe_actions = [
        {a: rng.uniform(0, 1, mpe.action_space(a).shape).astype(np.float32) for a in mpe.agents}
        for _ in range(500)
    ]
    _rate(ours, our_actions, 200)  # compile the numba kernels, warm caches
    _rate(mpe, mpe_actions, 200)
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
    print(f"mpe2   simple_spread_v3, N=5, continuous:           {mpe_rate:8.0f} steps/s")
    print(f"ratio  {vform_rate / mpe_rate:.2f}x (goal 10x)")
    print(
        json.dumps(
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
            }
        )
    )


if __name__ == "__main__":
    main()
