"""Soak test: 10^5 control steps of env + DMPC on one controller that never resets.

Episodes of the scenario run back to back: when one ends (the formation reaches the goal, or
``max_steps``), the env is reset and the SAME :class:`DMPCPolicy` carries on without
``policy.reset()``, as a controller on a robot that runs for days would. That is valid: a
robot's warm start is then its last plan, clipped into the bounds and improved by the solve,
and every prediction it reads from the bus is at most one step old (the leader's own is
published first in each step), so only the first step of an episode starts from a stale
guess. Whatever the policy or env keeps per step shows up as memory growth.

After ``--warmup`` untimed steps (kernels loaded, caches and allocator pools filled; the env
is reset twice at the start, which fills the map's box-shape pool) the
resident set size is read from ``/proc/self/statm`` (``resource`` where there is no /proc)
every ``--sample-every`` steps. Reported as the last line, one JSON object:

* RSS at the start and end of the measured steps, its growth and the least-squares slope
  (MB per 10^5 steps), and whether the growth stayed under ``--limit-mb``;
* the growth left once glibc's ``malloc_trim`` has returned the freed heap it keeps (where
  there is glibc): RSS also grows through fragmentation, which is not memory held;
* the growth in live Python memory blocks (``sys.getallocatedblocks``): it sees a leak of
  small objects long before the allocator asks the OS for more pages, which a short run
  hides in the heap the numba compile freed;
* the mean step time (``act`` + ``env.step``; resets are not timed) of the first and the
  last 10 % of the measured steps, and their drift.

    python benchmarks/soak.py [--steps 100000] [--scenario paper] [--limit-mb 20] [--quick]
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import gc
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

import vform_env
from controllers.policy import DMPCPolicy

from _common import emit, parse_args, require_at_least

QUICK = {"steps": 3000, "warmup": 300, "sample_every": 100}
_STATM = Path("/proc/self/statm")
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _malloc_trim():
    """glibc's ``malloc_trim`` (``None`` elsewhere): hands freed heap back to the OS."""
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


def peak_rss_mb() -> float:
    """This process's peak resident set size so far [MB]."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1e6 if sys.platform == "darwin" else peak * 1024 / 1e6  # bytes vs KiB


def rss_mb() -> float:
    """This process's resident set size now [MB]; the peak where the OS has no /proc."""
    try:
        return int(_STATM.read_text().split()[1]) * _PAGE / 1e6
    except OSError:
        return peak_rss_mb()


class Soak:
    """The env and the policy, stepped across episode boundaries."""

    def __init__(self, scenario: str, seed: int) -> None:
        self.env = vform_env.parallel_env(scenario)
        self.policy = DMPCPolicy.from_env(self.env)
        # Reset twice: replacing the first World fills the map's pool of box shapes
        # (vform_env.obstacle_shapes), a cache of one set kept for the run (like the kernels),
        # which the measured steps would otherwise count at their first episode boundary.
        self.env.reset(seed=seed)
        self.observations, self.infos = self.env.reset(seed=seed)
        self.policy.reset()  # once, before the first step: from then on it never resets
        self.episodes = 0
        self.goals = 0
        self.fallbacks = 0

    def run(self, steps: int, times: np.ndarray | None = None) -> None:
        """``steps`` control steps; each one's seconds go to ``times[k]`` when given."""
        env, policy = self.env, self.policy
        for k in range(steps):
            start = time.perf_counter()
            actions = policy.act(self.observations, self.infos)
            self.observations, _, terminations, _, self.infos = env.step(actions)
            if times is not None:
                times[k] = time.perf_counter() - start
            # Counted from the report, not PolicyStats, whose layout is the policy's business.
            self.fallbacks += sum(o != "solved" for o in policy.last_report.outcome)
            if not env.agents:
                self.episodes += 1
                self.goals += all(terminations.values())
                # Unseeded: the env's RNG carries on, so each episode draws new noise.
                self.observations, self.infos = env.reset()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000, help="measured control steps")
    parser.add_argument("--warmup", type=int, default=2000, help="untimed steps first")
    parser.add_argument("--sample-every", type=int, default=1000, help="steps between RSS reads")
    parser.add_argument("--scenario", default="paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit-mb", type=float, default=20.0, help="allowed RSS growth")
    args = parse_args(parser, QUICK, argv)
    # 20 steps: two 10 % windows of two steps each.
    require_at_least(parser, args, {"--steps": 20, "--warmup": 0, "--sample-every": 1})
    if args.sample_every > args.steps:
        parser.error(f"--sample-every must be <= --steps={args.steps}, got {args.sample_every}")

    soak = Soak(args.scenario, args.seed)
    # Allocated before the baseline read, so the soak's own records are not counted.
    times = np.zeros(args.steps)
    samples = args.steps // args.sample_every
    rss, at = np.zeros(samples + 1), np.zeros(samples + 1)
    soak.run(args.warmup)
    gc.collect()
    rss[0], blocks = rss_mb(), sys.getallocatedblocks()
    begin = time.perf_counter()
    for s in range(1, samples + 1):
        lo = (s - 1) * args.sample_every
        soak.run(args.sample_every, times[lo : lo + args.sample_every])
        rss[s], at[s] = rss_mb(), lo + args.sample_every
    rest = args.steps - samples * args.sample_every
    soak.run(rest, times[args.steps - rest :])
    gc.collect()
    end_rss, blocks = rss_mb(), sys.getallocatedblocks() - blocks
    wall = time.perf_counter() - begin
    # RSS also grows when the allocator keeps freed pages (fragmentation, e.g. from the new
    # World every reset builds); what is left after trimming is what is really held.
    trim = _malloc_trim()
    trimmed = None
    if trim is not None:
        trim(0)
        trimmed = rss_mb()

    window = max(1, args.steps // 10)
    first, last = float(np.mean(times[:window])), float(np.mean(times[-window:]))
    growth = end_rss - rss[0]
    slope = float(np.polyfit(at, rss, 1)[0]) * 1e5 if samples >= 2 else float("nan")
    figures = {
        "scenario": args.scenario,
        "robots": len(soak.env.possible_agents),
        "steps": args.steps,
        "warmup_steps": args.warmup,
        "episodes": soak.episodes,
        "episodes_at_goal": soak.goals,
        "fallbacks": soak.fallbacks,
        "wall_s": round(wall, 2),
        "rss_start_mb": round(float(rss[0]), 2),
        "rss_end_mb": round(end_rss, 2),
        "rss_growth_mb": round(growth, 3),
        "rss_end_trimmed_mb": None if trimmed is None else round(trimmed, 2),
        "rss_growth_trimmed_mb": None if trimmed is None else round(trimmed - rss[0], 3),
        "rss_slope_mb_per_1e5_steps": round(slope, 3),
        "peak_rss_mb": round(peak_rss_mb(), 2),
        "python_blocks_growth": blocks,
        "python_blocks_per_1000_steps": round(1000 * blocks / args.steps, 2),
        "step_ms_first_window": round(1e3 * first, 4),
        "step_ms_last_window": round(1e3 * last, 4),
        "step_time_drift_pct": round(100 * (last / first - 1), 2),
        "window_steps": window,
        "limit_mb": args.limit_mb,
        "rss_growth_ok": bool(growth < args.limit_mb),
        "quick": args.quick,
    }
    print(
        f"{args.steps} steps ({soak.episodes} episodes, {soak.goals} at the goal) on "
        f"{args.scenario} in {wall:.1f} s: RSS {rss[0]:.1f} -> {end_rss:.1f} MB "
        f"({growth:+.2f} MB, slope {slope:+.2f} MB per 10^5 steps; limit {args.limit_mb:g}), "
        f"{blocks:+d} Python blocks"
        + ("" if trimmed is None else f", {trimmed - rss[0]:+.2f} MB after malloc_trim")
        + "; "
        f"step {1e3 * first:.3f} -> {1e3 * last:.3f} ms (first vs last {window} steps)"
    )
    return emit(figures)


if __name__ == "__main__":
    main()
