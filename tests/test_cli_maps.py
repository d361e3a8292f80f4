"""Every command takes a map the same way (issue 15): ``--map FILE --start X,Y --goal X,Y``,
``--clearance``, ``--goal-heading`` and ``--scale`` on ``plan``, ``run``, ``compare``,
``sweep`` and ``train``, on ROS ``map_server`` maps; bad input is one line and exit status 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support import file_tree
from support import one_line as _one_line

from vform_cli import run_cmd
from vform_cli.main import build_parser, main
from vform_eval.compare import compare, comparison_refusal
from vform_eval.map_task import MapEntry, MapTask, formation_for
from vform_eval.run_folder import load_run

RESOLUTION = 0.05  # [m per cell], the depot's
START, GOAL = "1.2,3", "10.8,3"  # [m]: the ends of the depot's middle aisle
SCALE = ["--scale", "0.3"]  # robots of radius 0.09 m


def _write_ros(folder: Path, name: str, occupied: np.ndarray, resolution: float, unknown=None):
    """A ROS map_server map ``name.yaml`` + ``name.pgm`` (``mode: trinary``): occupied 0,
    free 254, unknown 205; ``occupied`` has row 0 at the bottom (y up), the image at the top."""
    pixels = np.where(occupied, 0, 254).astype(np.uint8)
    if unknown is not None:
        pixels[unknown] = 205
    image = np.flipud(pixels)
    rows, cols = image.shape
    (folder / f"{name}.pgm").write_bytes(f"P5\n{cols} {rows}\n255\n".encode() + image.tobytes())
    (folder / f"{name}.yaml").write_text(
        f"image: {name}.pgm\nresolution: {resolution}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    return folder / f"{name}.yaml"


def _depot_cells(pillar: tuple[float, float] | None = None) -> np.ndarray:
    """A 12 x 6 m depot at 0.05 m per cell: walls, two shelf blocks leaving a 4 m aisle,
    four pillars (and one more at ``pillar``). With the paper's defaults (clearance 3) every
    free point is too close to a wall; at ``--scale 0.3`` (clearance 0.9) the aisle is wide."""

    def cells(metres: float) -> int:
        return round(metres / RESOLUTION)

    occupied = np.zeros((cells(6), cells(12)), dtype=bool)
    occupied[0, :] = occupied[-1, :] = occupied[:, 0] = occupied[:, -1] = True
    occupied[: cells(1), cells(3) : cells(9)] = True
    occupied[cells(5) :, cells(3) : cells(9)] = True
    for x, y in ((2, 1), (2, 5), (10, 1), (10, 5), *([pillar] if pillar else [])):
        occupied[cells(y - 0.15) : cells(y + 0.15), cells(x - 0.15) : cells(x + 0.15)] = True
    return occupied


@pytest.fixture
def depot(tmp_path) -> Path:
    return _write_ros(tmp_path, "depot", _depot_cells(), RESOLUTION)


@pytest.fixture
def small_map(tmp_path) -> Path:
    """A 60 x 30 cell ROS map in the paper's units (1 per cell): a block in the middle and
    a patch of unknown cells (trinary: unknown is not free)."""
    occupied = np.zeros((30, 60), dtype=bool)
    occupied[10:20, 25:35] = True
    unknown = np.zeros_like(occupied)
    unknown[:4, :8] = True
    return _write_ros(tmp_path, "small", occupied, 1.0, unknown=unknown)


def _depot_args(depot: Path) -> list[str]:
    return ["--map", str(depot), "--start", START, "--goal", GOAL]


def _status(argv: list[str]) -> int:
    """``vform ARGV``'s exit status, argparse's own errors (a SystemExit) included."""
    try:
        return main(argv)
    except SystemExit as exit_:
        return exit_.code


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plan_map_writes_the_figure(tmp_path, small_map, capsys):
    out = tmp_path / "plan.png"
    argv = ["plan", "--map", str(small_map), "--start", "5,25", "--goal", "55,5", "--out"]
    assert main([*argv, str(out)]) == 0
    assert _is_png(out) and f"wrote {out}" in capsys.readouterr().out
    # The same figure with the flags a user adds: clearance, final heading, scale.
    extra = ["--clearance", "2", "--goal-heading", "-90", "--scale", "1", "--overwrite"]
    assert main([*argv, str(out), *extra]) == 0 and _is_png(out)


def test_the_depot_is_refused_at_the_papers_size_and_planned_at_scale_03(tmp_path, depot, capsys):
    out = tmp_path / "depot.png"
    err = _one_line(
        capsys,
        main(["plan", *_depot_args(depot), "--out", str(out)]),
        "inside the inflated obstacle zone",
    )
    assert "clearance 3" in err and not out.exists()
    assert main(["plan", *_depot_args(depot), *SCALE, "--out", str(out)]) == 0
    assert _is_png(out)


def _env_of(argv: list[str]):
    return run_cmd.build_env(build_parser().parse_args(["run", "--out", "unused", *argv]))


def test_scale_reaches_the_env_the_v_and_the_planning(depot):
    env = _env_of([*_depot_args(depot), *SCALE, "--goal-heading", "90"])
    assert env.length_scale == pytest.approx(0.3)
    assert env.config.robot_radius == pytest.approx(0.09)
    assert env.config.obstacle_radius == pytest.approx(0.75)
    # The scenario is planned for the V flown: spacing 2 S, at the map's scale.
    assert env.scenario.formation.spacing == pytest.approx(0.6)
    assert env.formation_spec.spacing == pytest.approx(0.6)
    assert env.scenario.length_scale == pytest.approx(0.3)
    assert env.scenario.goal_heading == 90.0
    # The path keeps the scaled clearance (0.9 m) from the obstacles (to a cell or two).
    assert env.grid.clearance(env.scenario.path).min() >= 0.9 - 2 * RESOLUTION
    # Explicit values win over the scale.
    env = _env_of([*_depot_args(depot), *SCALE, "--set", "spacing=0.5", "--clearance", "1"])
    assert env.formation_spec.spacing == 0.5 == env.scenario.formation.spacing
    assert env.grid.clearance(env.scenario.path).min() >= 1 - 2 * RESOLUTION


def test_run_on_the_depot_at_scale_03_records_the_scale(tmp_path, depot, capsys):
    out = tmp_path / "run"
    argv = ["run", *_depot_args(depot), *SCALE, "--max-steps", "50", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["scenario"] == "depot"
    assert meta["env_options"]["length_scale"] == pytest.approx(0.3)
    assert meta["env_options"]["robot_radius"] == pytest.approx(0.09)
    assert meta["env_overrides"]["length_scale"] == pytest.approx(0.3)
    assert meta["dmpc"]["length_scale"] == pytest.approx(0.3)  # the DMPC is scaled too
    record = load_run(out)
    assert record.meta["env_options"]["length_scale"] == pytest.approx(0.3)
    assert record.robot_radius == pytest.approx(0.09)
    assert record.formation_spacing == pytest.approx(0.6)
    # The V flew in the depot, clear of its shelves and pillars.
    assert summary["min_clearance"] > 0
    xmin, xmax, ymin, ymax = record.grid.extent
    assert (record.poses[..., 0] > xmin).all() and (record.poses[..., 0] < xmax).all()
    assert (record.poses[..., 1] > ymin).all() and (record.poses[..., 1] < ymax).all()


def test_compare_on_a_map(tmp_path, depot, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", *_depot_args(depot), *SCALE, "--policy", "pf,random"]
    argv += ["--episodes", "1", "--max-steps", "30", "--quiet", "--no-plots", "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["policies"]) == {"pf", "random"}
    result = json.loads((out / "comparison.json").read_text())
    (entry,) = result["entries"]
    assert entry["label"] == "depot/0" and entry["map"]["file"] == str(depot)
    assert len(entry["map"]["grid_sha256"]) == 64 and len(entry["content_hash"]) == 64
    assert result["suite"] == "depot" and result["env_overrides"] == {"length_scale": 0.3}
    assert result["dmpc"]["length_scale"] == pytest.approx(0.3)
    assert {row["policy"] for row in result["rows"]} == {"pf", "random"}
    assert all(row["entry"] == "depot/0" and row["steps"] <= 30 for row in result["rows"])
    assert "on map `depot`" in (out / "comparison.md").read_text()
    assert comparison_refusal(out) is None  # a folder vform compare may replace


def test_train_on_a_map_then_run_the_model_there(tmp_path, depot, capsys):
    """PPO and BC train on the map's scenario (planned for --seed at --scale), record the map
    in train.json, and the PPO model then drives a run on the same map."""
    model = tmp_path / "ppo"
    argv = ["train", "--algo", "ppo", *_depot_args(depot), *SCALE, "--timesteps", "640"]
    argv += ["--envs", "1", "--hp", "n_steps=64", "--hp", "batch_size=64", "--max-steps", "40"]
    assert main([*argv, "--quiet", "--out", str(model)]) == 0
    assert json.loads(capsys.readouterr().out)["num_timesteps"] >= 640
    summary = json.loads((model / "train.json").read_text())
    assert summary["source"] == "map" and summary["scenario"] == "depot"
    (task,) = summary["tasks"]
    assert task["map"]["file"] == str(depot) and task["map"]["start"] == [1.2, 3.0]
    assert summary["env_options"]["length_scale"] == pytest.approx(0.3)
    run_dir = tmp_path / "run"
    argv = ["run", "--policy", f"ppo:{model / 'model.zip'}", *_depot_args(depot), *SCALE]
    assert main([*argv, "--max-steps", "20", "--quiet", "--out", str(run_dir)]) == 0
    assert load_run(run_dir).poses.shape[0] == 21  # the start and 20 steps
    bc = tmp_path / "bc"
    argv = ["train", "--algo", "bc", *_depot_args(depot), *SCALE, "--timesteps", "200"]
    assert main([*argv, "--hp", "epochs=1", "--max-steps", "30", "--quiet", "--out", str(bc)]) == 0
    capsys.readouterr()
    summary = json.loads((bc / "train.json").read_text())
    assert summary["source"] == "map" and summary["tasks"][0]["map"]["file"] == str(depot)


def test_train_refuses_bad_input_before_planning_the_map(tmp_path, depot, capsys, monkeypatch):
    """No source at all, an unwritable --out, a bad --hp or --set, a missing --init or
    --resume: one line each, and the map is never planned (planning is the first work; the
    training checks its output folder before it too)."""

    def planned(*args, **kwargs):
        raise AssertionError("the map was planned before the input was checked")

    monkeypatch.setattr(MapTask, "build", planned)
    argv = ["train", "--algo", "ppo", "--timesteps", "64", "--out", str(tmp_path / "m")]
    _one_line(capsys, _status(argv), "give --scenario NAME, --suite NAME or --map FILE")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    base = ["train", "--algo", "ppo", *_depot_args(depot), *SCALE, "--timesteps", "64"]
    out = ["--out", str(tmp_path / "m")]
    for extra, message in [
        (["--out", str(blocker / "m")], str(blocker)),
        ([*out, "--hp", "bogus=1"], "bogus"),
        ([*out, "--set", "bogus=1"], "bogus"),
        ([*out, "--init", str(tmp_path / "none")], "not found"),
        ([*out, "--resume", str(tmp_path / "none.zip")], "not found"),
    ]:
        _one_line(capsys, _status([*base, *extra]), message)
    assert blocker.read_text() == "not a folder"
    assert not (tmp_path / "m").exists()


def test_sweep_on_a_map_resumes_and_refuses_a_changed_map(tmp_path, depot, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", *_depot_args(depot), *SCALE, "--grid", "sigma_pos=0,0.01"]
    argv += ["--max-steps", "20", "--quiet", "--no-plots", "--out", str(out)]
    assert main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["episodes"] == 2 and first["ran"] == 2
    result = json.loads((out / "sweep.json").read_text())
    assert result["map"]["file"] == str(depot) and result["fixed"] == {"length_scale": 0.3}
    cell = json.loads(next((out / "cells").iterdir()).read_text())
    assert cell["settings"]["map"] == result["map"]
    assert cell["settings"]["dmpc"]["length_scale"] == pytest.approx(0.3)
    # A rerun reuses both episodes.
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["reused"] == 2
    # The same file name with another map inside: refused, nothing in the folder touched.
    before = file_tree(out)
    _write_ros(depot.parent, "depot", _depot_cells(pillar=(0.6, 0.6)), RESOLUTION)
    err = _one_line(capsys, main(argv), "was run with other settings")
    assert "map" in err
    assert file_tree(out) == before


MISUSE = [
    (["--map", "{map}"], "--map needs --start X,Y and --goal X,Y"),
    (["--map", "{map}", "--start", START], "--map needs --start X,Y and --goal X,Y"),
    (["--start", START], "--start goes with --map FILE"),
    (["--clearance", "1", "--goal-heading", "0"], "--clearance/--goal-heading go with --map"),
    (["{depot}", "--clearance", "0"], "argument --clearance: expected a distance > 0"),
    (["{depot}", "--clearance", "-1"], "argument --clearance: expected a distance > 0"),
    (["{depot}", "--clearance", "inf"], "argument --clearance: expected a distance > 0"),
    (["{depot}", "--scale", "0"], "argument --scale: expected a length scale in [1e-06, 1e+06]"),
    (["{depot}", "--scale", "-0.3"], "argument --scale: expected a length scale in"),
    (["{depot}", "--scale", "2e6"], "argument --scale: expected a length scale in"),
    (["{depot}", "--scale", "big"], "argument --scale: expected a length scale"),
    (["{depot}", "--goal-heading", "north"], "argument --goal-heading: expected a heading"),
    (["{depot}", "--goal-heading", "nan"], "argument --goal-heading: expected a heading"),
    (["{depot}", "--start", "1,2,3"], "argument --start: expected X,Y (two numbers)"),
]
# What each command needs besides the map flags, its output named {out}.
COMMANDS = {
    "run": ["run", "--quiet", "--out", "{out}"],
    "plan": ["plan", "--out", "{out}.png"],
    "compare": ["compare", "--policy", "pf", "--quiet", "--out", "{out}"],
    "sweep": ["sweep", "--grid", "sigma_pos=0", "--quiet", "--out", "{out}"],
    "train": ["train", "--algo", "ppo", "--timesteps", "64", "--quiet", "--out", "{out}"],
}


def _argv(words: list[str], tmp_path: Path, depot: Path) -> list[str]:
    expanded = []
    for word in words:
        if word == "{depot}":
            expanded += _depot_args(depot)
        else:
            expanded.append(word.format(out=tmp_path / "out", map=depot))
    return expanded


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize(("extra", "expected"), MISUSE)
def test_misuse_is_one_line_before_any_work(tmp_path, depot, capsys, command, extra, expected):
    before = file_tree(tmp_path)
    _one_line(capsys, _status(_argv([*COMMANDS[command], *extra], tmp_path, depot)), expected)
    assert file_tree(tmp_path) == before


@pytest.mark.parametrize(
    ("command", "source"),
    [
        ("run", "--scenario"),
        ("plan", "--scenario"),
        ("sweep", "--scenario"),
        ("compare", "--suite"),
        ("train", "--scenario"),
        ("train", "--suite"),
    ],
)
def test_a_scenario_and_a_map_are_one_line(tmp_path, depot, capsys, command, source):
    argv = [*COMMANDS[command], source, "smoke" if source == "--suite" else "open", "{depot}"]
    _one_line(
        capsys,
        _status(_argv(argv, tmp_path, depot)),
        f"give either {source} or --map, not both",
    )
    assert not (tmp_path / "out").exists()


def test_scale_twice_and_seeds_without_a_map_are_one_line(tmp_path, depot, capsys):
    twice = [*COMMANDS["sweep"], "{depot}", *SCALE, "--set", "length_scale=0.3"]
    _one_line(capsys, _status(_argv(twice, tmp_path, depot)), "length_scale is given twice")
    seeds = [*COMMANDS["compare"], "--seed", "0-2"]
    _one_line(capsys, _status(_argv(seeds, tmp_path, depot)), "--seed goes with --map")
    gridded = [*COMMANDS["sweep"], "{depot}", "--grid", "length_scale=0.3,0.5"]
    _one_line(capsys, _status(_argv(gridded, tmp_path, depot)), "give it as a fixed option")
    train = ["train", "--algo", "ppo", "--scenario", "open", "--timesteps", "10", "--scale", "0"]
    _one_line(capsys, _status([*train, "--out", str(tmp_path / "t")]), "argument --scale")
    assert not (tmp_path / "out").exists() and not (tmp_path / "t").exists()


def test_bad_maps_and_points_are_one_line(tmp_path, depot, capsys):
    out = tmp_path / "p.png"

    def plan(map_file: Path, start: str = START, goal: str = GOAL) -> int:
        argv = ["plan", "--out", str(out), *SCALE, "--map", str(map_file)]
        return main([*argv, "--start", start, "--goal", goal])

    (tmp_path / "junk.yaml").write_text("image: [unclosed\n")
    _one_line(capsys, plan(tmp_path / "junk.yaml"), "junk.yaml")
    _one_line(capsys, plan(tmp_path / "none.yaml"), "map file not found")
    # In a shelf; outside the map; the aisle walled off (no path at the clearance).
    assert "obstacle" in _one_line(capsys, plan(depot, start="5,0.5"), "start")
    _one_line(capsys, plan(depot, goal="30,3"), "outside the map")
    walled = _depot_cells()
    walled[:, int(6 / RESOLUTION)] = True
    _one_line(capsys, plan(_write_ros(tmp_path, "walled", walled, RESOLUTION)), "no path from")
    assert not out.exists()


def test_map_entries_in_python(tmp_path, depot):
    """compare() takes map entries beside suite entries: one built for another V than the
    options fly is refused; formation_for scales the paper's spacing only."""
    task = MapTask.load(depot, (1.2, 3), (10.8, 3))
    assert task.as_dict()["grid_sha256"] == MapTask.load(depot, (1, 3), (10, 3)).digest
    options = {"length_scale": 0.3}
    assert formation_for(options).spacing == pytest.approx(0.6)
    assert formation_for({**options, "spacing": 1.0}).spacing == 1.0
    entry = MapEntry(task, 0, task.build(0, formation_for(options), 0.3))
    assert entry.label == "depot/0" and entry.as_dict()["map"] == task.as_dict()
    with pytest.raises(ValueError, match="built for another V"):
        compare([entry], ["pf"], overrides={**options, "num_robots": 7}, max_steps=2)
    result = compare([entry], ["pf"], overrides=options, max_steps=2, name="depot")
    assert result["suite"] == "depot" and result["rows"][0]["entry"] == "depot/0"


def test_the_shipped_sample_map_flies_the_readmes_own_map_recipe(tmp_path):
    # examples/maps/depot.yaml: a ROS map with a negative origin, as ROS maps usually have.
    shipped = Path(__file__).resolve().parents[1] / "examples" / "maps" / "depot.yaml"
    assert "origin: [-6.0, -3.0, 0.0]" in shipped.read_text()
    where = ["--map", str(shipped), "--start", "-4.8,0", "--goal", "4.8,0", "--scale", "0.3"]
    assert main(["plan", *where, "--out", str(tmp_path / "depot.png")]) == 0
    run = tmp_path / "run"
    assert main(["run", *where, "--max-steps", "20", "--quiet", "--out", str(run)]) == 0
    with np.load(run / "run.npz") as data:
        assert data["poses"][0, :, 0].max() < -3.5  # the V starts at the aisle's west end


@pytest.mark.parametrize("scale", ["1e-6", "1e-4"])
def test_a_length_scale_far_too_small_for_the_map_is_refused_before_planning(
    tmp_path, depot, capsys, scale
):
    # Robots of 3e-7 m on a 5 cm map: the path would be sampled into ~10^8 points (it hung).
    argv = ["plan", *_depot_args(depot), "--scale", scale, "--out", str(tmp_path / "p.png")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "would be sampled into" in err and "is the scale right?" in err, err
    assert len(err.splitlines()) == 1 and not (tmp_path / "p.png").exists()
