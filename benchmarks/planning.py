"""Benchmark of the planner on a 200 x 200 cluttered map, and of big maps end to end.

Part 1 times A*, CHOMP and the whole ``plan_reference`` (A* + CHOMP + time parameterisation)
on a seeded 200 x 200 cluttered map, as the median of several runs after a warm-up that
compiles (or loads) the numba kernels.

Part 2 (issue 15, "big maps stay fast") generates a warehouse scan of 1674 x 1006 cells at
0.03 m (50 x 30 m: outer walls, double racks with 3 m aisles, an 8 m main aisle lined with
pillars, ragged edges and sensor speckle; ~15 % occupied; seeded) and times, each against its
goal: loading it as ``.npy`` and as a ROS YAML + PGM pair from a temporary folder, building the
``GridMap``, planning A* + CHOMP from one corner of the warehouse to the other (through the
aisles), resetting the env on it, and the env's steps per second there against the paper map
(5 robots, pre-drawn random actions, interleaved rounds, the median round: the method of
``env_throughput.py``). It also builds a 4000 x 4000 map at 20 % occupancy, the size at which
the former KD-tree index took 600 MB and 3.9 s. Figures are medians of ``--repeats`` runs.

Prints a table, then, as the last line, one JSON object.

Usage::

    python benchmarks/planning.py [--size 200] [--seed 0] [--repeats 7] [--clearance 1.5]
                                  [--big-resolution 0.03] [--steps 2000] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.ndimage import distance_transform_edt

import vform_env
from vform_env.gridmap import GridMap
from vform_env.planning import (
    NoPathError,
    astar,
    chomp,
    inflate,
    plan_path,
    plan_reference,
    raw_polyline,
    resample_count,
)
from vform_env.scenarios import from_grid

from _common import emit, parse_args, require_at_least

GOAL_S = 1.0  # plan_reference on 200 x 200 should take under a second
V_OFFSETS = np.array([[-1.41, 1.41], [-2.83, 2.83], [-1.41, -1.41], [-2.83, -2.83]])
# Issue 15, item 4: goals on the 1674 x 1006 warehouse. Steps: "the same speed as the paper
# map", read as at least 90 % of its rate (the two are measured in the same process).
BIG_GOALS_S = {"load_npy": 0.5, "load_yaml": 0.5, "plan": 2.0, "env_reset": 1.0}
STEPS_RATIO_GOAL = 0.9
WAREHOUSE_M = (50.22, 30.18)  # width x height: 1674 x 1006 cells at 0.03 m
HUGE_CELLS = 4000  # side of the 20 %-occupied map the KD-tree needed 600 MB for
QUICK = {"size": 60, "repeats": 2, "big_resolution": 0.12, "steps": 200, "huge": 1000}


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


def warehouse_map(resolution: float, seed: int) -> np.ndarray:
    """The occupancy (row 0 = lowest y) of a generated 50 x 30 m warehouse scan.

    Lengths are in metres, so every resolution gets the same building: 0.25 m outer walls,
    double racks (2.2 m deep, 2.7 m bays, posts at the bay ends, pallets in ~70 % of the bays)
    across both halves with 3 m aisles, a free 8 m main aisle along the middle with 0.45 m
    pillars on its edges every 8 m, and what a lidar scan adds: ragged edges (cells flipped
    along every obstacle boundary) and speckle within 0.4 m of obstacles.
    """
    rng = np.random.default_rng(seed)
    width, height = WAREHOUSE_M
    rows, cols = round(height / resolution), round(width / resolution)
    occ = np.zeros((rows, cols), dtype=bool)

    def box(x0: float, y0: float, x1: float, y1: float) -> None:
        c0, c1 = round(x0 / resolution), round(x1 / resolution)
        r0, r1 = round(y0 / resolution), round(y1 / resolution)
        occ[max(r0, 0) : max(min(r1, rows), 0), max(c0, 0) : max(min(c1, cols), 0)] = True

    wall = 0.25
    for x0, y0, x1, y1 in ((0, 0, width, wall), (0, height - wall, width, height)):
        box(x0, y0, x1, y1)
    for x0 in (0, width - wall):
        box(x0, 0, x0 + wall, height)
    aisle_lo, aisle_hi = height / 2 - 4.0, height / 2 + 4.0
    x = 4.0
    while x + 2.2 < width - 4.0:
        for y_lo, y_hi in ((wall + 1.5, aisle_lo - 0.5), (aisle_hi + 0.5, height - wall - 1.5)):
            y = y_lo
            while y < y_hi - 0.1:
                bay_end = min(y + 2.7, y_hi)
                for post in (x, x + 1.05, x + 2.1):
                    box(post, y, post + 0.1, y + 0.1)
                if rng.random() < 0.8:
                    for side in (0.0, 1.05):
                        if rng.random() < 0.9:
                            box(x + 0.1 + side, y + 0.15, x + 1.0 + side, bay_end - 0.05)
                y = bay_end
            box(x, y_hi - 0.1, x + 2.2, y_hi)  # the rack's end frame
        x += 5.2
    for px in np.arange(6.0, width - 3.0, 8.0):
        for py in (aisle_lo - 0.2, aisle_hi - 0.25):
            box(px, py, px + 0.45, py + 0.45)
    edge = (occ ^ np.roll(occ, 1, axis=0)) | (occ ^ np.roll(occ, 1, axis=1))
    occ |= edge & (rng.random(occ.shape) < 0.3)
    occ &= ~(edge & (rng.random(occ.shape) < 0.1))
    near = distance_transform_edt(~occ) * resolution < 0.4
    occ |= near & (rng.random(occ.shape) < 0.01)
    return occ


def write_map_files(occ: np.ndarray, resolution: float, folder: Path) -> tuple[Path, Path]:
    """``map.npy`` and a ROS ``map.yaml`` + ``map.pgm`` pair (trinary) of ``occ`` in ``folder``."""
    np.save(folder / "map.npy", occ)
    # map_server pictures: top row first, occupied black, free 254 (p = 0.004 < free_thresh).
    Image.fromarray(np.where(np.flipud(occ), 0, 254).astype(np.uint8)).save(folder / "map.pgm")
    (folder / "map.yaml").write_text(
        f"image: map.pgm\nresolution: {resolution}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    return folder / "map.npy", folder / "map.yaml"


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


def _rate(env, actions: list[dict], steps: int) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for k in range(steps):
        env.step(actions[k % len(actions)])
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - start)


def cells_seen(env, actions: list[dict], steps: int) -> float:
    """Mean obstacle cells each robot senses per step (what the env's obstacle terms and infos
    process), replaying the timed rounds' actions: the two maps' workloads differ in it."""
    env.reset(seed=0)
    cfg = env.config
    counts = np.zeros(env.world.num_robots, dtype=np.int64)
    cells = np.zeros((env.world.num_robots, max(cfg.max_obstacles, cfg.obs_obstacles), 2))
    seen = []
    for k in range(steps):
        env.step(actions[k % len(actions)])
        env.grid.nearest_cells_into(
            env.world.poses[:, :2], cfg.obstacle_filter_radius, cells, counts
        )
        seen.append(counts.mean())
    return float(np.mean(seen))


def step_rates(big_scenario, steps: int, rounds: int) -> tuple[float, float, list, object]:
    """Median steps/s of the env on the big map and on the paper map, rounds interleaved."""
    horizon = steps + 1  # no timed round is cut by a truncation reset
    envs = [
        vform_env.parallel_env(big_scenario, num_robots=5, max_steps=horizon),
        vform_env.parallel_env("paper", num_robots=5, max_steps=horizon),
    ]
    rng = np.random.default_rng(0)
    high = envs[0].action_space("robot_0").high
    actions = [
        {a: rng.uniform(-high, high).astype(np.float32) for a in envs[0].possible_agents}
        for _ in range(500)
    ]
    for env in envs:
        _rate(env, actions, min(steps, 200))  # compile the kernels, warm the caches
    rates = [[], []]
    for _ in range(rounds):
        for env, found in zip(envs, rates, strict=True):
            found.append(_rate(env, actions, steps))
    seen = [cells_seen(env, actions, min(steps, 500)) for env in envs]
    return statistics.median(rates[0]), statistics.median(rates[1]), seen, envs[0]


def plan_cluttered(args) -> tuple[list, dict]:
    """Part 1: A*, CHOMP and plan_reference on the cluttered map."""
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
    rows = [
        ("map", f"{args.size}x{args.size}, seed {seed}, {100 * grid.occupancy.mean():.1f} % occ."),
        ("inflated (clearance)", f"{100 * inflate(grid, args.clearance).mean():.1f} % "),
        ("A* cells / length", f"{len(path.cells)} / {path.length:.2f}"),
        ("smooth points / length", f"{len(smooth)} / {planned.length:.2f}"),
        ("max curvature A* -> CHOMP", f"{raw_k:.3f} -> {smooth_k:.3f} 1/unit"),
        ("reference duration", f"{reference.duration:.1f} s"),
        ("A* median", f"{1e3 * astar_s:.2f} ms"),
        ("CHOMP median", f"{1e3 * chomp_s:.2f} ms"),
        ("plan_reference median", f"{1e3 * total_s:.2f} ms (goal {GOAL_S:g} s)"),
    ]
    figures = {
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
    }
    return rows, figures


def big_maps(args) -> tuple[list, dict]:
    """Part 2: the warehouse scan, loaded, planned on and simulated."""
    res, repeats = args.big_resolution, args.repeats
    occ = warehouse_map(res, args.seed)
    rows_n, cols_n = occ.shape
    width, height = cols_n * res, rows_n * res
    times: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as folder:
        npy, yaml_file = write_map_files(occ, res, Path(folder))
        GridMap.load(npy, res), GridMap.load(yaml_file)  # compile / warm the readers
        times["load_npy"], grid = median_time(lambda: GridMap.load(npy, res), repeats)
        times["load_yaml"], ros = median_time(lambda: GridMap.load(yaml_file), repeats)
    if not (np.array_equal(ros.occupancy, occ) and np.array_equal(grid.occupancy, occ)):
        raise RuntimeError("the map files do not load back as the generated map")
    times["gridmap_build"], grid = median_time(lambda: GridMap(occ, res), repeats)
    index_mb = grid.index_nbytes / 2**20
    corner = 1.2  # metres from the walls: the strip between the walls and the rack ends
    start, goal = (corner, corner), (width - corner, height - corner)
    plan_path(grid, start, goal, 0.5)  # warm-up: the A* kernel, numba's cache
    times["plan"], planned = median_time(lambda: plan_path(grid, start, goal, 0.5), repeats)
    # The env flies a V of robots of 15 cm (length_scale 0.5: spacing 1 m, r_obs 1.25 m) down
    # the main aisle, end to end: the paper's V in metres does not fit the aisle at the goal
    # (its wing slots would lie in the racks' barrier, so the scenario is refused).
    scenario = from_grid(
        grid, (4.0, height / 2), (width - 4.0, height / 2), name="warehouse", length_scale=0.5
    )
    big_rate, paper_rate, seen, env = step_rates(scenario, args.steps, max(1, repeats // 2))
    times["env_reset"], _ = median_time(lambda: env.reset(seed=0), repeats)
    huge = np.random.default_rng(args.seed).random((args.huge, args.huge)) < 0.2
    tracemalloc.start()
    t0 = time.perf_counter()
    GridMap(huge)
    huge_s = time.perf_counter() - t0
    huge_peak_mb = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    ratio = big_rate / paper_rate
    figures = {
        "big_map": f"{cols_n}x{rows_n}",
        "big_resolution": res,
        "big_occupied_pct": round(100 * float(occ.mean()), 2),
        "big_obstacle_boxes": env.world.num_obstacle_shapes,
        "gridmap_index_mb": round(index_mb, 3),
        "gridmap_build_s": round(times["gridmap_build"], 6),
        "big_plan_points": len(planned.smooth),
        "big_plan_length": round(planned.length, 3),
        "big_steps_per_s": round(big_rate, 1),
        "paper_steps_per_s": round(paper_rate, 1),
        "steps_ratio": round(ratio, 3),
        "steps_ratio_goal": STEPS_RATIO_GOAL,
        "steps_goal_met": bool(ratio >= STEPS_RATIO_GOAL),
        "big_cells_seen_per_robot": round(seen[0], 2),
        "paper_cells_seen_per_robot": round(seen[1], 2),
        "huge_map": f"{args.huge}x{args.huge}",
        "huge_gridmap_build_s": round(huge_s, 6),
        "huge_gridmap_peak_mb": round(huge_peak_mb, 2),
    }
    for name, goal in BIG_GOALS_S.items():
        figures[f"{name}_s"] = round(times[name], 6)
        figures[f"{name}_goal_s"] = goal
        figures[f"{name}_goal_met"] = bool(times[name] < goal)
    rows = [
        ("warehouse map", f"{cols_n}x{rows_n} at {res:g} m, {figures['big_occupied_pct']} % occ."),
        ("obstacle boxes / index", f"{figures['big_obstacle_boxes']} / {index_mb:.2f} MB"),
        *(
            (f"{name} median", f"{1e3 * times[name]:.1f} ms (goal {goal:g} s)")
            for name, goal in BIG_GOALS_S.items()
        ),
        ("GridMap build median", f"{1e3 * times['gridmap_build']:.1f} ms"),
        ("plan corner to corner", f"{len(planned.smooth)} points, {planned.length:.1f} m"),
        ("steps/s warehouse / paper", f"{big_rate:.0f} / {paper_rate:.0f} = {ratio:.2f}"),
        ("obstacle cells seen / robot", f"{seen[0]:.1f} warehouse, {seen[1]:.1f} paper"),
        (f"GridMap {args.huge}^2 at 20 %", f"{1e3 * huge_s:.0f} ms, peak {huge_peak_mb:.0f} MB"),
    ]
    return rows, figures


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--clearance", type=float, default=1.5)
    parser.add_argument("--big-resolution", type=float, default=0.03, help="warehouse m/cell")
    parser.add_argument("--steps", type=int, default=2000, help="env steps per timed round")
    parser.add_argument("--huge", type=int, default=HUGE_CELLS, help="side of the huge map")
    args = parse_args(parser, QUICK, argv)
    # Below 30 cells the 10-cell free corners leave no clutter to plan around; above 0.15 m
    # per cell the warehouse's 0.1 m rack posts vanish.
    require_at_least(
        parser,
        args,
        {"--size": 30, "--repeats": 1, "--clearance": 0, "--steps": 1, "--huge": 1},
    )
    if not 0.01 <= args.big_resolution <= 0.15:
        parser.error(f"--big-resolution must be in [0.01, 0.15], got {args.big_resolution}")

    rows, figures = plan_cluttered(args)
    big_rows, big_figures = big_maps(args)
    width = max(len(name) for name, _ in rows + big_rows)
    print(f"planning benchmark, median of {args.repeats} runs after a warm-up")
    for name, value in rows + big_rows:
        print(f"  {name:<{width}}  {value}")
    return emit({**figures, **big_figures, "repeats": args.repeats, "quick": args.quick})


if __name__ == "__main__":
    main()
