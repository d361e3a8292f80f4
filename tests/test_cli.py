"""The ``vform`` command: run, report, plan, scenarios, and bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from controllers.config import PARAM_NAMES, DMPCConfig
from vform_cli.main import build_parser, joined_negative_values, main
from vform_eval import policies, run_folder

ROOT = Path(__file__).resolve().parents[1]
RUN_FILES = {
    "run.npz",
    "meta.json",
    "metrics.json",
    "table2.md",
    "table3.md",
    "trajectories.png",
    "position_error.png",
    "heading_error.png",
}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "paper"
    code = main(
        [
            "run",
            "--scenario",
            "paper",
            "--policy",
            "dmpc",
            "--out",
            str(out),
            "--max-steps",
            "40",
            "--quiet",
            "--video",
        ]
    )
    assert code == 0
    return out


def test_run_writes_every_file(short_run):
    assert RUN_FILES | {"animation.gif"} <= {p.name for p in short_run.iterdir()}
    with np.load(short_run / "run.npz") as data:
        t, poses = data["t"], data["poses"]
        assert t.shape == (41,) and poses.shape == (41, 5, 3)
        assert data["measured"].shape == data["targets"].shape == (41, 5, 3)
        assert data["commands"].shape == (40, 5, 3) and data["solve_time"].shape == (40, 5)
        assert data["reference"].shape == (41, 3)
        assert data["grid"].dtype == bool and data["origin"].shape == (2,)
        assert data["agents"].tolist() == [f"robot_{i}" for i in range(5)]
        assert int(data["leader"]) == 2 and float(data["robot_radius"]) > 0
    metrics = json.loads((short_run / "metrics.json").read_text())
    robot = metrics["robots"]["robot_0"]
    assert set(robot["pos_error"]) == set(robot["heading_error_deg"]) == {"min", "max", "avg"}
    assert {"collisions", "min_clearance"} <= set(robot)
    assert {
        "mean_solve_s",
        "max_solve_s",
        "std_solve_s",
        "peak_mean_solve_s",
        "peak_step",
        "mean_cycle_s",
    } <= set(metrics["solver"])
    assert {"collisions", "min_clearance", "goal_reached", "time_to_goal_s"} <= set(metrics)
    assert "| robot_2 | Leader |" in (short_run / "table2.md").read_text()
    assert "Mean total DMPC cycle time" in (short_run / "table3.md").read_text()


def test_metrics_are_recomputable_from_the_arrays(short_run):
    with np.load(short_run / "run.npz") as data:
        error = np.hypot(*(data["poses"][:, 0, :2] - data["targets"][:, 0, :2]).T)
        solve = data["solve_time"]
    metrics = json.loads((short_run / "metrics.json").read_text())
    assert metrics["robots"]["robot_0"]["pos_error"]["avg"] == pytest.approx(error.mean())
    assert metrics["solver"]["max_solve_s"] == pytest.approx(solve.max())


def test_report_recomputes_what_run_wrote(short_run, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "run.npz").write_bytes((short_run / "run.npz").read_bytes())
    (copy / "meta.json").write_bytes((short_run / "meta.json").read_bytes())
    assert main(["report", str(copy)]) == 0
    assert json.loads((copy / "metrics.json").read_text()) == json.loads(
        (short_run / "metrics.json").read_text()
    )
    assert (copy / "table2.md").read_text() == (short_run / "table2.md").read_text()
    assert (copy / "table3.md").read_text() == (short_run / "table3.md").read_text()


def test_figures_are_real_images(short_run):
    for name in ("trajectories.png", "position_error.png", "heading_error.png"):
        with Image.open(short_run / name) as image:
            pixels = np.asarray(image.convert("L"))
            assert image.size[0] > 400 and pixels.std() > 5  # not blank


def _fails(args, capsys, message):
    code = main(args)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and message in err, err
    return err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--scenario", "moon"], "unknown scenario 'moon'"),
        (["--policy", "magic"], "unknown policy 'magic'"),
        (["--solver", "ipopt"], "unknown solver 'ipopt'"),
        (["--map", "nowhere.png", "--start", "1,1", "--goal", "5,5"], "map file not found"),
        (["--map", "m.npy"], "--map needs --start"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_leaves_no_folder(tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    _fails(["run", "--out", str(out), "--max-steps", "5", "--quiet", *extra], capsys, message)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_bad_maps_and_points(tmp_path, capsys):
    (tmp_path / "junk.png").write_bytes(b"garbage")
    _fails(
        [
            "run",
            "--out",
            str(tmp_path / "a"),
            "--map",
            str(tmp_path / "junk.png"),
            "--start",
            "1,1",
            "--goal",
            "5,5",
            "--quiet",
        ],
        capsys,
        "not a readable image",
    )
    grid = np.zeros((30, 40), dtype=bool)
    grid[10:20, 10:20] = True
    np.save(tmp_path / "map.npy", grid)
    err = _fails(
        [
            "run",
            "--out",
            str(tmp_path / "b"),
            "--map",
            str(tmp_path / "map.npy"),
            "--start",
            "15,15",
            "--goal",
            "35,25",
            "--quiet",
        ],
        capsys,
        "start",
    )
    assert "obstacle" in err
    _fails(
        [
            "run",
            "--out",
            str(tmp_path / "c"),
            "--map",
            str(tmp_path / "map.npy"),
            "--start",
            "3,3",
            "--goal",
            "3,99",
            "--quiet",
        ],
        capsys,
        "goal",
    )
    assert not any(p.is_dir() for p in tmp_path.iterdir())


def test_existing_folder_is_not_overwritten(short_run, capsys):
    _fails(
        ["run", "--out", str(short_run), "--max-steps", "5", "--quiet"], capsys, "already exists"
    )
    assert (short_run / "metrics.json").is_file()


def test_a_failure_while_writing_leaves_no_folder(tmp_path, monkeypatch, short_run):
    record = run_folder.load_run(short_run)

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(run_folder, "plot_errors", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        run_folder.save_run(record, tmp_path / "run")
    assert list(tmp_path.iterdir()) == []


def test_user_map_run(tmp_path):
    grid = np.zeros((40, 60), dtype=bool)
    grid[15:25, 28:32] = True
    Image.fromarray(np.where(np.flipud(grid), 0, 255).astype(np.uint8)).save(tmp_path / "m.png")
    out = tmp_path / "mine"
    assert (
        main(
            [
                "run",
                "--map",
                str(tmp_path / "m.png"),
                "--start",
                "8,20",
                "--goal",
                "52,20",
                "--max-steps",
                "20",
                "--quiet",
                "--out",
                str(out),
                "--no-noise",
            ]
        )
        == 0
    )
    assert json.loads((out / "meta.json").read_text())["noise"] is False


def test_plan_and_scenarios_commands(tmp_path, capsys):
    assert main(["plan", "--scenario", "maze", "--out", str(tmp_path / "plan.png")]) == 0
    with Image.open(tmp_path / "plan.png") as image:
        assert image.size[0] > 400
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    assert "paper" in out
    # Every suite with its entries: the hard suite's conditions are named where users look.
    hard = next(line for line in out.splitlines() if line.startswith("suite hard "))
    assert "(24 entries)" in hard and "paper-faults/0" in hard


def test_console_script_help():
    result = subprocess.run(
        [sys.executable, "-m", "vform_cli.main", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    for command in ("run", "report", "plan", "scenarios"):
        assert command in result.stdout


def test_paper_experiment_example(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "paper_experiment.py"),
            "--out",
            str(tmp_path / "api"),
            "--max-steps",
            "30",
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    assert '"goal_reached": false' in result.stdout  # 30 steps are not enough to arrive
    assert {p.name for p in (tmp_path / "api").iterdir()} >= RUN_FILES


def test_video_is_mp4_where_ffmpeg_exists(short_run, tmp_path, monkeypatch):
    # A stand-in ffmpeg that checks the raw frames it is fed and writes the output file.
    fake = tmp_path / "bin" / "ffmpeg"
    fake.parent.mkdir()
    fake.write_text(
        "#!/usr/bin/env python3\n"
        "import sys\n"
        "args = sys.argv[1:]\n"
        "w, h = map(int, args[args.index('-s') + 1].split('x'))\n"
        "data = sys.stdin.buffer.read()\n"
        "assert data and len(data) % (w * h * 3) == 0\n"
        "open(args[-1], 'wb').write(b'mp4:%d' % (len(data) // (w * h * 3)))\n"
    )
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}:{os.environ['PATH']}")
    record = run_folder.load_run(short_run)
    run_folder.save_run(record, tmp_path / "run", video=True)
    assert (tmp_path / "run" / "animation.mp4").read_bytes() == b"mp4:%d" % len(range(0, 41, 5))
    assert not (tmp_path / "run" / "animation.gif").exists()


def test_conflicting_or_misspelt_choices(tmp_path, capsys):
    _fails(
        [
            "run",
            "--out",
            str(tmp_path / "a"),
            "--scenario",
            "open",
            "--map",
            "m.npy",
            "--start",
            "1,1",
            "--goal",
            "2,2",
        ],
        capsys,
        "either --scenario or --map",
    )
    _fails(
        ["run", "--out", str(tmp_path / "b"), "--policy", "pf:model.zip"],
        capsys,
        "pf takes no path",
    )
    assert not any(tmp_path.iterdir())


def test_a_changed_suite_scenario_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    from vform_env import suites

    real = suites.suite("smoke")
    changed = [suites.SuiteEntry(e.scenario, e.seed, "f" * 64, e.max_steps) for e in real]
    monkeypatch.setattr(suites, "suite", lambda name: changed)
    _fails(
        [
            "compare",
            "--suite",
            "smoke",
            "--policy",
            "pf",
            "--out",
            str(tmp_path / "c"),
            "--quiet",
        ],
        capsys,
        "differs from the frozen",
    )


def test_table3_is_not_applicable_without_a_solver(tmp_path):
    out = tmp_path / "pf"
    assert (
        main(
            [
                "run",
                "--scenario",
                "open",
                "--policy",
                "pf",
                "--max-steps",
                "10",
                "--quiet",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "solver" not in json.loads((out / "metrics.json").read_text())
    assert "| Mean solve time per robot [s] | n/a |" in (out / "table3.md").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["min_clearance"] is None  # no obstacles on the open map
    assert metrics["robots"]["robot_1"]["paper_role"] == "F1"


def test_set_passes_env_options(tmp_path, capsys):
    out = tmp_path / "set"
    assert (
        main(
            [
                "run",
                "--scenario",
                "open",
                "--policy",
                "pf",
                "--max-steps",
                "5",
                "--quiet",
                "--set",
                "sensing_radius=4.5",
                "--set",
                "formation=2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    _fails(
        [
            "run",
            "--scenario",
            "open",
            "--max-steps",
            "5",
            "--set",
            "max_steps=9",
            "--quiet",
            "--out",
            str(tmp_path / "twice"),
        ],
        capsys,
        "max_steps is given twice",
    )
    _fails(
        [
            "run",
            "--scenario",
            "open",
            "--set",
            "sensng_radius=4",
            "--quiet",
            "--out",
            str(tmp_path / "typo"),
        ],
        capsys,
        "unknown env option",
    )
    cmp = tmp_path / "cmp"
    assert (
        main(
            [
                "compare",
                "--suite",
                "smoke",
                "--policy",
                "pf",
                "--max-steps",
                "5",
                "--set",
                "obs_obstacles=4",
                "--no-plots",
                "--quiet",
                "--out",
                str(cmp),
            ]
        )
        == 0
    )
    assert json.loads((cmp / "comparison.json").read_text())["env_overrides"] == {
        "obs_obstacles": 4
    }


def _spy_on_dmpc_configs(monkeypatch) -> list:
    """Records the DMPCConfig of every DMPC policy built (then builds it as usual)."""
    configs = []
    real = policies.DMPCPolicy.from_env

    def spy(env, config, *args, **kwargs):
        configs.append(config)
        return real(env, config, *args, **kwargs)

    monkeypatch.setattr(policies.DMPCPolicy, "from_env", spy)
    return configs


def test_dmpc_options_reach_the_controller_and_are_recorded(tmp_path, monkeypatch, short_run):
    configs = _spy_on_dmpc_configs(monkeypatch)
    out = tmp_path / "literal"
    argv = ["run", "--scenario", "open", "--max-steps", "3", "--quiet", "--out", str(out)]
    assert main([*argv, "--dmpc", "separation_weight=0", "--dmpc", "terminal_weight=[1,2,3]"]) == 0
    (config,) = configs
    # The paper's exact cost: no robot-robot term; every other field keeps its default.
    assert config.separation_weight == 0 and config.terminal_weight == (1.0, 2.0, 3.0)
    assert config.cost_parameters()[PARAM_NAMES.index("separation_weight")] == 0.0
    assert config.replace(separation_weight=8.0, terminal_weight=(20.0, 20.0, 2.0)) == DMPCConfig()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["solver"] == "sqp"
    assert meta["dmpc"] == {"separation_weight": 0, "terminal_weight": [1.0, 2.0, 3.0]}
    # Without --dmpc the run folder's meta.json is what it always was.
    assert "dmpc" not in json.loads((short_run / "meta.json").read_text())


def test_dmpc_solver_names_the_backend_when_solver_is_not_given(tmp_path, monkeypatch):
    configs = _spy_on_dmpc_configs(monkeypatch)
    out = tmp_path / "slsqp"
    argv = ["run", "--scenario", "open", "--max-steps", "2", "--quiet", "--out", str(out)]
    assert main([*argv, "--dmpc", "solver=slsqp"]) == 0
    assert configs[0].solver == "slsqp"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["solver"] == "slsqp" and "dmpc" not in meta  # the backend has its own key


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            ["--dmpc", "separaton_weight=0"],
            "unknown DMPCConfig key 'separaton_weight' (did you mean 'separation_weight'?)",
        ),
        (["--dmpc", "separation_weight=-1"], "separation_weight must be"),
        (["--dmpc", "horizon=two"], "horizon must be"),
        (["--dmpc", "hessian=newton"], "hessian must be"),
        (["--dmpc", "horizon=3", "--dmpc", "horizon=4"], "--dmpc horizon given more than once"),
        (["--dmpc", "solver=slsqp", "--solver", "sqp"], "the solver is given twice"),
        (["--dmpc", "solver=ipopt"], "unknown solver 'ipopt'"),
        (["--policy", "pf", "--dmpc", "horizon=3"], "--dmpc horizon: --dmpc sets options"),
    ],
)
def test_bad_dmpc_options_are_one_line_before_the_episode(tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    _fails(["run", "--scenario", "open", "--quiet", "--out", str(out), *extra], capsys, message)
    assert list(tmp_path.iterdir()) == []


def test_compare_takes_dmpc_options(tmp_path, capsys, monkeypatch):
    configs = _spy_on_dmpc_configs(monkeypatch)
    cmp = tmp_path / "cmp"
    argv = ["compare", "--suite", "smoke", "--max-steps", "2", "--no-plots", "--quiet"]
    assert main([*argv, "--policy", "dmpc,pf", "--dmpc", "separation_weight=0",
                 "--out", str(cmp)]) == 0  # fmt: skip
    assert configs and all(c.separation_weight == 0 for c in configs)
    saved = json.loads((cmp / "comparison.json").read_text())
    assert DMPCConfig.from_dict(saved["dmpc"]) == DMPCConfig(separation_weight=0)
    _fails(
        [*argv, "--policy", "pf,random", "--dmpc", "horizon=3", "--out", str(tmp_path / "x")],
        capsys,
        "--dmpc sets options of the dmpc policy",
    )
    _fails(
        [*argv, "--policy", "dmpc", "--dmpc", "horizon=0", "--out", str(tmp_path / "y")],
        capsys,
        "horizon must be",
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp"]


def test_negative_coordinates_are_values_not_options():
    # ROS map origins are usually negative: `--start -5,-15` is the start, not a flag.
    argv = ["plan", "--map", "m.yaml", "--start", "-5,-15", "--goal", "-1.5, 2e1", "--out", "p"]
    args = build_parser().parse_args(joined_negative_values(argv))
    assert args.start == (-5.0, -15.0) and args.goal == (-1.5, 20.0)
    assert joined_negative_values(["--start=-5,-15", "-5"]) == ["--start=-5,-15", "-5"]
    assert joined_negative_values(["--quiet", "--start", "-x,1"]) == ["--quiet", "--start", "-x,1"]


def test_version(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    printed = capsys.readouterr().out.split()
    assert printed[0] == "vform" and printed[1][0].isdigit()


@pytest.mark.parametrize(
    ("old", "new", "value"),
    [
        (["compare", "--policies", "pf,random"], ["compare", "--policy", "pf,random"], "policies"),
        (["compare", "--seeds", "0-2"], ["compare", "--seed", "0-2"], "seeds"),
        (["sweep", "--policies", "pf"], ["sweep", "--policy", "pf"], "policies"),
        (["sweep", "--seeds", "0,3"], ["sweep", "--seed", "0,3"], "seeds"),
        (["run", "--steps", "5"], ["run", "--max-steps", "5"], "max_steps"),
    ],
)
def test_old_spellings_of_a_flag_still_work_and_say_which_to_use(capsys, old, new, value):
    parser = build_parser()
    rest = ["--out", "x"]
    assert getattr(parser.parse_args([*old, *rest]), value) == getattr(
        parser.parse_args([*new, *rest]), value
    )
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [
        f"vform {old[0]}: warning: {old[1]} is deprecated, use {new[1]} "
        "(the old spelling goes in vform 0.2)"
    ]


@pytest.mark.parametrize("command", ["run", "compare", "sweep", "train", "plan", "scenarios"])
def test_every_help_shows_the_defaults(capsys, command):
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 0)" in text or "(default 0)" in text  # the seed's
    assert "--policies" not in text and "--seeds" not in text and "--steps " not in text


def test_a_run_that_reaches_its_goal_ends_its_progress_bar_at_100_percent(tmp_path, capsys):
    # The bar counts to the episode cap; the goal comes earlier, and the bar says complete.
    assert main(["run", "--scenario", "open", "--out", str(tmp_path / "run")]) == 0
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert "100%" in bar, bar
    steps = json.loads((tmp_path / "run" / "metrics.json").read_text())["steps"]
    assert f"{steps}/{steps}" in bar, bar


def test_the_first_run_says_at_once_that_it_compiles_kernels(tmp_path, monkeypatch, capsys):
    argv = ["plan", "--scenario", "open", "--out", str(tmp_path / "open.png")]
    assert main(argv) == 0  # the kernels are cached by now: nothing said
    assert "compiling the numba kernels" not in capsys.readouterr().err
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "empty-cache"))  # as on a first run
    assert main([*argv[:-1], str(tmp_path / "again.png")]) == 0
    err = capsys.readouterr().err
    assert err.startswith("vform: compiling the numba kernels on this first run")
