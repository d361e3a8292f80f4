"""Every benchmark runs in ``--quick`` mode and reports sane figures as its last JSON line.

Nothing here asserts a speed: only that each script runs on the installed packages, exits 0,
and that what it reports is present, finite and of the right sign or type.
"""

import argparse
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"

# The big-map figures of benchmarks/planning.py with a goal in seconds (issue 15, item 4).
BIG_MAP_GOALS = ("load_npy", "load_yaml", "plan", "env_reset")
# Per benchmark: figures that must be finite and > 0, figures that must be finite (any sign),
# and flags that must be booleans.
EXPECTED = {
    "env_throughput": (
        (
            "vform_steps_per_s",
            "mpe2_steps_per_s",
            "ratio",
            "output_only_steps_per_s",
            "output_only_ratio",
            "physics_only_steps_per_s",
            "outputs_and_physics_steps_per_s",
            "outputs_and_physics_ratio",
            "goal_step_budget_us",
            "outputs_and_physics_us",
            "rounds",
            "steps_per_round",
            "vector_env_steps_per_s",
            "vmas_env_steps_per_s",
            "vector_ratio",
            "vector_batch",
        ),
        ("rest_of_step_us",),
        ("goal_met", "vector_goal_met"),
    ),
    "planning": (
        (
            "astar_s",
            "chomp_s",
            "total_s",
            "path_length",
            "astar_length",
            "max_curvature",
            *(f"{name}_{figure}" for name in BIG_MAP_GOALS for figure in ("s", "goal_s")),
            "big_resolution",
            "big_occupied_pct",
            "big_obstacle_boxes",
            "gridmap_index_mb",
            "gridmap_build_s",
            "big_plan_points",
            "big_plan_length",
            "big_steps_per_s",
            "paper_steps_per_s",
            "steps_ratio",
            "steps_ratio_goal",
            "huge_gridmap_build_s",
            "huge_gridmap_peak_mb",
        ),
        (),
        ("goal_met", "steps_goal_met", *(f"{name}_goal_met" for name in BIG_MAP_GOALS)),
    ),
    "solver": (
        (
            *(
                f"{name}_{figure}"
                for name in ("sqp", "sqp-gn", "sqp-bfgs-identity", "slsqp", "slsqp-fd")
                for figure in ("median_us", "p99_us", "call_median_us")
            ),
            "slsqp-fd-numpy_median_us",
            "ratio_slsqp_over_sqp",
            "ratio_slsqp_fd_over_sqp",
            "ratio_slsqp_fd_numpy_over_sqp",
            "ratio_slsqp_over_sqp_call",
            "ratio_slsqp_fd_over_sqp_call",
            "cost_grad_us",
            "cost_grad_python_call_us",
            "cycle_ms_n5",
            "cycle_ms_n11",
            "cycle_us_per_robot_n5",
            "per_robot_cycle_ratio_largest_over_smallest",
        ),
        ("sqp_median_gap_pct", "sqp_p95_gap_pct", "slsqp_median_gap_pct", "slsqp-fd_p95_gap_pct"),
        ("goal_ratio_150x_met", "goal_gap_below_0.1pct_met", "n11_within_control_period"),
    ),
    "rl_throughput": (
        ("train_steps", "torch_threads", "best_vector_ppo_transitions_per_s"),
        (),
        ("goal_met",),
    ),
    "soak": (
        (
            "steps",
            "episodes",
            "rss_start_mb",
            "rss_end_mb",
            "peak_rss_mb",
            "step_ms_first_window",
            "step_ms_last_window",
            "window_steps",
        ),
        (
            "rss_growth_mb",
            "rss_slope_mb_per_1e5_steps",
            "step_time_drift_pct",
            "python_blocks_growth",
        ),
        ("rss_growth_ok",),
    ),
}


def run_benchmark(name: str, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(BENCHMARKS / f"{name}.py"), *flags],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )


@pytest.fixture(scope="module", params=sorted(EXPECTED))
def quick_run(request) -> tuple[str, dict]:
    result = run_benchmark(request.param, "--quick")
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.strip().splitlines()
    assert lines, f"{request.param} printed nothing"
    report = json.loads(lines[-1])
    assert isinstance(report, dict), lines[-1]
    return request.param, report


def is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def test_benchmarks_are_all_covered():
    scripts = {p.stem for p in BENCHMARKS.glob("*.py") if not p.name.startswith("_")}
    assert scripts == set(EXPECTED)


def test_quick_mode_reports_sane_figures(quick_run):
    name, report = quick_run
    positive, finite, flags = EXPECTED[name]
    assert report["quick"] is True
    for key in positive:
        assert is_number(report[key]) and math.isfinite(report[key]) and report[key] > 0, key
    for key in finite:
        assert is_number(report[key]) and math.isfinite(report[key]), key
    for key in flags:
        assert isinstance(report[key], bool), key
    machine = report["machine"]
    assert machine["cpu_count"] >= 1 and machine["usable_cpus"] >= 1
    assert machine["processor"] and machine["python"]


def test_quick_mode_figures_agree_with_each_other(quick_run):
    name, report = quick_run
    if name == "env_throughput":
        assert report["mpe2_env"] in ("simple_spread_v3", "simple_spread_v4")
        ratio = report["vform_steps_per_s"] / report["mpe2_steps_per_s"]
        assert report["ratio"] == pytest.approx(ratio, rel=1e-2)
        assert report["goal_met"] == (report["ratio"] >= report["goal_ratio"])
        ratio = report["output_only_steps_per_s"] / report["mpe2_steps_per_s"]
        assert report["output_only_ratio"] == pytest.approx(ratio, rel=1e-2)
        # The floor is a step of both parts and nothing else: slower than either alone.
        parts = 1 / report["output_only_steps_per_s"] + 1 / report["physics_only_steps_per_s"]
        assert report["outputs_and_physics_steps_per_s"] == pytest.approx(1 / parts, rel=1e-2)
        assert report["outputs_and_physics_us"] == pytest.approx(1e6 * parts, rel=1e-2)
        budget = 1e6 / (report["goal_ratio"] * report["mpe2_steps_per_s"])
        assert report["goal_step_budget_us"] == pytest.approx(budget, rel=1e-2)
        rest = 1e6 / report["vform_steps_per_s"] - 1e6 * parts
        assert report["rest_of_step_us"] == pytest.approx(rest, rel=1e-2, abs=0.05)
        ratio = report["vector_env_steps_per_s"] / report["vmas_env_steps_per_s"]
        assert report["vector_ratio"] == pytest.approx(ratio, rel=1e-2)
        assert report["vector_goal_met"] == (report["vector_ratio"] >= report["vector_goal_ratio"])
    elif name == "planning":
        # Corner to corner of the map: no path is shorter than the straight line.
        size = int(report["map"].split("x")[0])
        assert report["path_length"] >= math.hypot(size - 5, size - 5)
        assert report["goal_met"] == (report["total_s"] < report["goal_s"])
        for name in BIG_MAP_GOALS:
            assert report[f"{name}_goal_met"] == (report[f"{name}_s"] < report[f"{name}_goal_s"])
        ratio = report["big_steps_per_s"] / report["paper_steps_per_s"]
        assert report["steps_ratio"] == pytest.approx(ratio, rel=1e-2)
        assert report["steps_goal_met"] == (report["steps_ratio"] >= report["steps_ratio_goal"])
        # The warehouse: a scan 10-20 % occupied, planned on from corner to corner (1.2 m from
        # the walls), its index a quarter of a byte per cell.
        cols, rows = map(int, report["big_map"].split("x"))
        width, height = cols * report["big_resolution"], rows * report["big_resolution"]
        assert 10 <= report["big_occupied_pct"] <= 20
        assert report["big_plan_length"] >= math.hypot(width - 2.4, height - 2.4)
        assert report["gridmap_index_mb"] * 2**20 <= 0.26 * rows * cols
    elif name == "solver":
        assert report["repeats"] >= 1 and 1 <= report["problems"] <= report["recorded"]
        for backend in ("sqp", "sqp-gn", "sqp-bfgs-identity", "slsqp", "slsqp-fd"):
            assert report[f"{backend}_problems"] == report["problems"]
            assert 0 <= report[f"{backend}_mean_iterations"] <= 5  # the paper's 5 iterations
            # The p95 gap is at least the median gap.
            assert report[f"{backend}_p95_gap_pct"] >= report[f"{backend}_median_gap_pct"]
        assert report["goal_ratio_150x_met"] == (report["ratio_slsqp_fd_over_sqp"] >= 150)
    elif name == "rl_throughput":
        rows = report["rows"]
        assert {(row["sub_envs"], row["variant"]) for row in rows} == {
            (1, "vector"),
            (1, "inproc"),
            (1, "subproc"),
        }
        for row in rows:
            assert row["step_transitions_per_s"] > 0 and row["ppo_transitions_per_s"] > 0
        best = max(row["ppo_transitions_per_s"] for row in rows if row["variant"] == "vector")
        assert report["best_vector_ppo_transitions_per_s"] == best
        assert report["goal_met"] == (best >= report["goal_transitions_per_s"])
    elif name == "soak":
        assert report["window_steps"] == report["steps"] // 10
        # The paper episode is truncated at 2581 steps at the latest, so the measured
        # 3000 steps cross at least one reset of the env under the same policy.
        assert report["episodes"] >= 1 and report["episodes_at_goal"] <= report["episodes"]
        growth = report["rss_end_mb"] - report["rss_start_mb"]
        assert report["rss_growth_mb"] == pytest.approx(growth, abs=0.02)
        assert report["rss_growth_ok"] == (report["rss_growth_mb"] < report["limit_mb"])
        assert report["peak_rss_mb"] >= report["rss_start_mb"] - 1.0
        # A controller that never resets keeps nothing per step: a per-step record list
        # (PolicyStats before its running statistics) adds ~4 live blocks every step.
        assert report["python_blocks_growth"] < report["steps"] / 10
        trimmed = report["rss_growth_trimmed_mb"]  # None without glibc
        assert trimmed is None or (is_number(trimmed) and math.isfinite(trimmed))


@pytest.mark.parametrize(
    ("name", "flags", "names"),
    [
        ("soak", ("--quick", "--steps", "5"), "--steps"),
        ("soak", ("--quick", "--sample-every", "0"), "--sample-every"),
        ("solver", ("--quick", "--sizes", "1,5"), "--sizes"),
        ("solver", ("--quick", "--repeats", "0"), "--repeats"),
    ],
)
def test_bad_flags_exit_2_with_a_one_line_error(name, flags, names):
    result = run_benchmark(name, *flags)
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()[-1]
    assert error.startswith(f"{name}.py: error: {names} ")
    assert "Traceback" not in result.stderr


def test_explicit_flags_win_over_the_quick_presets():
    # Loaded from its file: the benchmarks folder is not a package, and sys.path stays as is.
    spec = importlib.util.spec_from_file_location("_common", BENCHMARKS / "_common.py")
    common = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(common)

    def parse(argv):
        parser = argparse.ArgumentParser()
        parser.add_argument("--steps", type=int, default=1000)
        parser.add_argument("--rounds", type=int, default=5)
        return common.parse_args(parser, {"steps": 10, "rounds": 1}, argv)

    assert (parse([]).steps, parse([]).rounds, parse([]).quick) == (1000, 5, False)
    quick = parse(["--quick"])
    assert (quick.steps, quick.rounds, quick.quick) == (10, 1, True)
    mixed = parse(["--steps", "50", "--quick"])
    assert (mixed.steps, mixed.rounds) == (50, 1)
