"""Quickstart: the env.step loop to copy first.

Creates the default scenario, runs a policy (here: random actions, replace with yours),
and saves a few rendered frames as an animated GIF.

    python examples/quickstart.py --max-steps 100 --out runs/quickstart
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

import vform_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper")
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    args = parser.parse_args()

    env = vform_env.parallel_env(args.scenario, render_mode="rgb_array", max_steps=args.max_steps)
    observations, infos = env.reset(seed=args.seed)
    for agent in env.agents:  # spaces are fixed and shared by every agent
        env.action_space(agent).seed(args.seed)
    frames, total_reward, collisions = [env.render()], 0.0, 0
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        total_reward += sum(rewards.values())
        collisions = sum(info["collisions_total"] for info in infos.values())
        if env.steps % 10 == 0:
            frames.append(env.render())
    env.close()

    args.out.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(frame)) for frame in frames]
    gif = args.out / "quickstart.gif"
    images[0].save(gif, save_all=True, append_images=images[1:], duration=200, loop=0)
    print(f"{env.steps} steps, team reward {total_reward:.1f}, collisions {collisions}")
    print(f"wrote {len(images)} frames to {gif}")


if __name__ == "__main__":
    main()
