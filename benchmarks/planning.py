"""Benchmark of the leader's path planner on a seeded 200 x 200 cluttered map.

Times A*, CHOMP and the whole ``plan_reference`` (A* + CHOMP + time parameterisation)
separately, as the median of several runs after a warm-up that compiles (or loads) the numba
A* kernel. Prints a table, then, as the last line, one JSON object.

Usage::

    python benchmarks/planning.py [--size 200] [--seed 0] [--repeats 7] [--clearance 1.5]
                                  [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from vform_env.gridmap import GridMap
from vform_env.planning import (
    NoPathError,
    astar,
    chomp,
    inflate,
    plan_reference,
    raw_polyline,
    resample_count,
)

from _common import emit, parse_args, require_at_least

GOAL_S = 1.0  # plan_reference on 200 x 200 should take under a second
V_OFFSETS = np.array([[-1.41, 1.41], [-2.83, 2.83], [-1.41, -1.41], [-2.83, -2.83]])
QUICK = {"size": 60, "repeats": 2}


def cluttered_map(size: int, seed: int, fraction: float = 0.2, corner: int = 10) -> GridMap:
    """Random axis-aligned rectangles until ``fraction`` of the cells is occupied.

    The ``corner x corner`` blocks at the lower-left and upper-right corners are kept free
    for the start and goal.
    """
    rng = np.random.default_rng(seed)
    occ = np.zeros((size, size), dtype=bool)
    while occ.mean() < fraction:
        h, w = rng.integers(2, max(3, size // 16), 2)
        r, c = rng.integers(0, size - h), rng.integers(0, size - w)
        occ[r : r + h, c : c + w] = True
    occ[:corner, :corner] = False
    occ[-corner:, -corner:] = False
    return GridMap(occ)


def max_curvature(points: np.ndarray) -> float:
    """Largest turning angle per unit length between consecutive segments."""
    seg = np.diff(points, axis=0)
    heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    return float(np.max(np.abs(np.diff(heading)) / np.hypot(*seg[1:].T)))


def median_time(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--clearance", type=float, default=1.5)
    args = parse_args(parser, QUICK, argv)
    # Below 30 cells the 10-cell free corners leave no clutter to plan around.
    require_at_least(parser, args, {"--size": 30, "--repeats": 1, "--clearance": 0})

    start = (2.5, 2.5)
    goal = (args.size - 2.5, args.size - 2.5)
    # The first seed whose map connects the corners at this clearance: the map stays fixed
    # for a given --seed, and the benchmark never times a failure.
    seed = args.seed
    while True:
        grid = cluttered_map(args.size, seed)
        try:
            astar(grid, start, goal, args.clearance)  # also the numba warm-up
            break
        except NoPathError:
            seed += 1

    astar_s, path = median_time(lambda: astar(grid, start, goal, args.clearance), args.repeats)
    raw = raw_polyline(path, start, goal)
    chomp(grid, raw, args.clearance)
    chomp_s, smooth = median_time(lambda: chomp(grid, raw, args.clearance), args.repeats)
    plan_reference(grid, start, goal, args.clearance, follower_offsets=V_OFFSETS)
    total_s, (planned, reference) = median_time(
        lambda: plan_reference(grid, start, goal, args.clearance, follower_offsets=V_OFFSETS),
        args.repeats,
    )
    raw_k = max_curvature(resample_count(raw, len(smooth)))
    smooth_k = max_curvature(smooth)

    occupied = grid.occupancy.mean()
    blocked = inflate(grid, args.clearance).mean()
    rows = [
        ("map", f"{args.size}x{args.size}, seed {seed}, {100 * occupied:.1f} % occupied"),
        ("inflated (clearance)", f"{100 * blocked:.1f} % ({args.clearance:g})"),
        ("A* cells / length", f"{len(path.cells)} / {path.length:.2f}"),
        ("smooth points / length", f"{len(smooth)} / {planned.length:.2f}"),
        ("max curvature A* -> CHOMP", f"{raw_k:.3f} -> {smooth_k:.3f} 1/unit"),
        ("reference duration", f"{reference.duration:.1f} s"),
        ("A* median", f"{1e3 * astar_s:.2f} ms"),
        ("CHOMP median", f"{1e3 * chomp_s:.2f} ms"),
        ("plan_reference median", f"{1e3 * total_s:.2f} ms (goal {GOAL_S:g} s)"),
    ]
    width = max(len(name) for name, _ in rows)
    print(f"planning benchmark, median of {args.repeats} runs after a warm-up")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    result = {
        "map": f"{args.size}x{args.size}",
        "seed": seed,
        "clearance": args.clearance,
        "astar_s": round(astar_s, 6),
        "chomp_s": round(chomp_s, 6),
        "total_s": round(total_s, 6),
        "goal_s": GOAL_S,
        "goal_met": bool(total_s < GOAL_S),
        "path_length": round(planned.length, 3),
        "astar_length": round(path.length, 3),
        "max_curvature": round(smooth_k, 4),
        "repeats": args.repeats,
        "quick": args.quick,
    }
    return emit(result)


if __name__ == "__main__":
    main()
