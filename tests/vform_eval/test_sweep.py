"""``vform_eval.sweep``: a grid of env options, every episode saved as it finishes, resumable,
never mixing settings, never touching a folder vform sweep did not write."""

from __future__ import annotations

import json
import os

import pytest
from support import file_tree

import vform_env
from vform_eval import sweep_episode
from vform_eval.stats import METRICS, aggregate
from vform_eval.sweep import sweep
from vform_eval.sweep_folder import MARKER, cell_file_name, sweep_refusal
from vform_eval.sweep_report import SWEPT_METRICS
from vform_io.paths import OutputFolderError

# Short episodes on the obstacle-free map: the grid, not the closed loop, is under test.
BASE = {"scenario": "open", "max_steps": 10}
GRID = {"sigma_pos": [0.0, 0.5], "measurement_dropout": [0, 0.3]}
TIMINGS = {"compute_time_per_step_s"}
ROW_KEYS = {key for key, _, _ in METRICS} | {
    "policy",
    "entry",
    "scenario",
    "episode",
    "seed",
    "steps",
    "cell",
    "cell_id",
    "content_hash",
}


def _without_timings(rows):
    return [{k: v for k, v in row.items() if k not in TIMINGS} for row in rows]


class _Counter:
    """Counts the episodes a sweep records; ``interrupt_after``: raise
    KeyboardInterrupt at that call (a Ctrl-C in the middle of an episode)."""

    def __init__(self, monkeypatch, interrupt_after: int | None = None):
        self.calls = 0
        self.interrupt_after = interrupt_after
        self._record = sweep_episode.record_episode
        monkeypatch.setattr(sweep_episode, "record_episode", self)

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.interrupt_after is not None and self.calls > self.interrupt_after:
            raise KeyboardInterrupt
        return self._record(*args, **kwargs)


@pytest.fixture(scope="module")
def full_sweep(tmp_path_factory):
    """A 2x2 grid, 2 seeds, 2 policies, with plots."""
    out = tmp_path_factory.mktemp("sweeps") / "full"
    outcome = sweep(
        out, GRID, policies=["pf", "random"], seeds=[0, 1], command="vform sweep", **BASE
    )
    return out, outcome


def test_a_grid_writes_a_row_per_policy_cell_and_seed_and_every_output(full_sweep):
    out, outcome = full_sweep
    result = json.loads((out / "sweep.json").read_text())
    assert result == outcome.result
    assert result["vform_sweep"] == 1 and result["command"] == "vform sweep"
    assert outcome.reused == 0 and outcome.ran == len(result["rows"]) == 2 * 2 * 2 * 2
    assert {
        (r["policy"], json.dumps(r["cell"], sort_keys=True), r["seed"]) for r in result["rows"]
    } == {
        (p, json.dumps({"sigma_pos": a, "measurement_dropout": b}, sort_keys=True), s)
        for p in ("pf", "random")
        for a in GRID["sigma_pos"]
        for b in GRID["measurement_dropout"]
        for s in (0, 1)
    }
    for row in result["rows"]:
        assert row.keys() >= ROW_KEYS
        assert row["steps"] == 10 and row["scenario"] == "open"
    assert len(list((out / "cells").iterdir())) == 16
    names = {p.name for p in out.iterdir()}
    expected = {"sweep.json", "sweep.md", "cells", MARKER}
    expected |= {"vs_sigma_pos.png", "vs_measurement_dropout.png"}
    expected |= {f"heatmap_{metric}.png" for metric in SWEPT_METRICS}
    assert names == expected
    for name in names - {"cells", MARKER, "sweep.json", "sweep.md"}:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / "sweep.md").read_text()
    cell_lines = [line for line in table.splitlines() if line.startswith("| 0")]
    assert len(cell_lines) >= 4  # one per cell (and the per-parameter tables)
    assert "goal rate (pf)" in table and "mean pos error (random)" in table


def test_the_aggregates_are_those_of_the_rows(full_sweep):
    _, outcome = full_sweep
    result = outcome.result
    assert len(result["aggregates"]) == 2 * 4
    for entry in result["aggregates"]:
        rows = [
            r
            for r in result["rows"]
            if r["policy"] == entry["policy"] and r["cell_id"] == entry["cell_id"]
        ]
        assert len(rows) == 2 and sorted(entry["seeds"]) == [0, 1]
        assert entry["stats"] == json.loads(json.dumps(aggregate(rows)))
    for key, entries in result["by_parameter"].items():
        for entry in entries:
            rows = [
                r
                for r in result["rows"]
                if r["policy"] == entry["policy"] and r["cell"][key] == entry["value"]
            ]
            assert len(rows) == 4  # the other parameter's two values x two seeds
            assert entry["stats"] == json.loads(json.dumps(aggregate(rows)))


def test_a_rerun_reuses_every_episode(full_sweep, monkeypatch):
    out, first = full_sweep
    cells = file_tree(out / "cells")
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "cells").iterdir()}
    counter = _Counter(monkeypatch)
    notes = []
    outcome = sweep(
        out, GRID, policies=["pf", "random"], seeds=[0, 1], log=notes.append, plots=False, **BASE
    )
    assert counter.calls == 0
    assert outcome.reused == 16 and outcome.ran == 0
    assert any("16 of 16 episodes already" in note for note in notes)
    assert file_tree(out / "cells") == cells
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cells").iterdir()} == stamps
    assert outcome.result["rows"] == first.result["rows"]
    assert not any(p.name.endswith(".png") for p in out.iterdir())  # --no-plots: no stale plot


def test_an_interrupted_sweep_resumes_only_the_missing_episodes(tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    kwargs = {"policies": ["pf", "random"], "seeds": [0, 1], "plots": False, **BASE}
    counter = _Counter(monkeypatch, interrupt_after=5)
    notes = []
    with pytest.raises(KeyboardInterrupt):
        sweep(out, GRID, log=notes.append, **kwargs)
    saved = sorted(p.name for p in (out / "cells").iterdir())
    assert len(saved) == 5
    assert not (out / "sweep.json").exists()
    assert "interrupted: 5 of 16 episodes saved" in notes[-1]
    assert sweep_refusal(out) is None  # still a sweep folder vform may write into
    monkeypatch.undo()
    counter = _Counter(monkeypatch)
    resumed = sweep(out, GRID, **kwargs)
    assert counter.calls == 11 and resumed.reused == 5 and resumed.ran == 11
    fresh = sweep(tmp_path / "fresh", GRID, **kwargs)
    assert _without_timings(resumed.result["rows"]) == _without_timings(fresh.result["rows"])


def test_a_foreign_folder_is_refused_and_left_as_it_was(tmp_path, monkeypatch):
    counter = _Counter(monkeypatch)
    mine = tmp_path / "mine"
    (mine / "cells").mkdir(parents=True)
    (mine / "notes.txt").write_text("my thesis")
    (mine / "cells" / "data.json").write_text("{}")
    marked = tmp_path / "marked"  # a sweep folder into which someone put a file
    marked.mkdir()
    (marked / MARKER).write_text('{"vform_sweep": 1}\n')
    (marked / "results.csv").write_text("1,2\n")
    in_cells = tmp_path / "in_cells"  # ... or a file into its cells/ folder
    (in_cells / "cells").mkdir(parents=True)
    (in_cells / MARKER).write_text('{"vform_sweep": 1}\n')
    (in_cells / "cells" / "keep.txt").write_text("x")
    (tmp_path / "file").write_text("x")
    os.symlink(tmp_path / "empty", tmp_path / "link")
    (tmp_path / "empty").mkdir()
    before = file_tree(tmp_path)
    for folder in (mine, marked, in_cells):
        for overwrite in (False, True):
            with pytest.raises(OutputFolderError, match="refusing to write into"):
                sweep(folder, GRID, policies=["pf"], overwrite=overwrite, **BASE)
    with pytest.raises(OutputFolderError, match="it is a file"):
        sweep(tmp_path / "file", GRID, policies=["pf"], **BASE)
    with pytest.raises(OutputFolderError, match="symbolic link"):
        sweep(tmp_path / "link", GRID, policies=["pf"], **BASE)
    assert counter.calls == 0
    assert file_tree(tmp_path) == before


def test_an_empty_folder_is_used(tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    outcome = sweep(out, {"sigma_pos": [0.1]}, policies=["pf"], plots=False, **BASE)
    assert outcome.ran == 1 and (out / MARKER).is_file()


def _one(out, **changes):
    kwargs = {
        "grid": {"sigma_pos": [0.1]},
        "policies": ["pf", "dmpc"],
        "plots": False,
        **BASE,
        **changes,
    }
    return sweep(out, **kwargs)


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"overrides": {"sensor_bias_pos": 0.05}}, "fixed"),
        ({"max_steps": 12}, "max_steps"),
        ({"dmpc": {"separation_weight": 0.0}}, "dmpc"),
        ({"grid": {"sigma_pos": [0.1], "noise": [True]}}, "grid_keys"),
    ],
)
def test_saved_episodes_of_other_settings_are_refused(tmp_path, monkeypatch, changes, named):
    out = tmp_path / "sweep"
    _one(out)
    before = file_tree(out)
    counter = _Counter(monkeypatch)
    with pytest.raises(ValueError, match=rf"other settings \({named}: .*use another --out"):
        _one(out, **changes)
    assert counter.calls == 0 and file_tree(out) == before
    replaced = _one(out, overwrite=True, **changes)  # clears what vform sweep wrote, only
    assert replaced.reused == 0 and replaced.ran == 2
    assert len(list((out / "cells").iterdir())) == 2
    assert not any(p.name.startswith(".sweep") for p in tmp_path.iterdir())


def test_a_changed_scenario_or_a_tampered_cell_file_is_refused(tmp_path):
    out = tmp_path / "sweep"
    _one(out, policies=["pf"])
    path = out / "cells" / cell_file_name("pf", {"sigma_pos": 0.1}, 0)
    payload = json.loads(path.read_text())
    payload["row"]["content_hash"] = "0" * 64
    path.write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="content hash 000000000000, which now builds to"):
        _one(out, policies=["pf"])
    path.write_text("{not json")
    with pytest.raises(ValueError, match="is not a vform sweep cell file"):
        _one(out, policies=["pf"])
    payload["seed"] = 3  # the content of another episode's file
    path.write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="its content is that of pf__"):
        _one(out, policies=["pf"])


def test_a_rerun_with_more_values_adds_to_what_is_saved(tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    _one(out, policies=["pf"])
    counter = _Counter(monkeypatch)
    grown = _one(out, policies=["pf", "random"], grid={"sigma_pos": [0.1, 0.2]}, seeds=[0, 1])
    assert grown.reused == 1 and counter.calls == 7
    assert grown.result["grid"] == {"sigma_pos": [0.1, 0.2]}
    smaller = _one(out, policies=["random"], grid={"sigma_pos": [0.2]}, seeds=[1])
    # sweep.json covers every episode in the folder, the command's first.
    assert smaller.ran == 0 and len(smaller.result["rows"]) == 8
    assert smaller.result["policies"] == ["random", "pf"]
    assert smaller.result["grid"] == {"sigma_pos": [0.1, 0.2]}  # numbers ascending


def test_stale_temporaries_of_a_killed_write_are_ours_and_removed(tmp_path):
    out = tmp_path / "sweep"
    _one(out, policies=["pf"])
    dead = 2**22 + 12345  # above the default pid_max: no such process
    stale = out / "cells" / f".pf__0123456789abcdef__seed0.json.partial-{dead}-0a1b2c3d.json"
    stale.write_text("{")
    marker = out / f".{MARKER}.partial-{dead}-0a1b2c3d"  # the marker's (it has no suffix)
    marker.write_text("{")
    assert sweep_refusal(out) is None
    _one(out, policies=["pf"])
    assert not stale.exists() and not marker.exists()


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        ({}, "the grid is empty"),
        ({"sigma_poss": [0.1]}, "'sigma_poss' is not an env option \\(did you mean 'sigma_pos'"),
        ({"sigma_pos": []}, "grid sigma_pos: no values"),
        ({"sigma_pos": [0, 0.0]}, "given twice"),
        ({"sigma_pos": [0.1, -1.0]}, "grid cell sigma_pos=-1.0: sigma_pos must be finite"),
        ({"measurement_dropout": [0.2, 1]}, "grid cell measurement_dropout=1: "),
        ({"num_robots": [3, 1]}, "grid cell num_robots=1: num_robots"),
    ],
)
def test_a_bad_grid_is_refused_before_any_episode(tmp_path, monkeypatch, grid, message):
    counter = _Counter(monkeypatch)
    with pytest.raises(ValueError, match=message):
        sweep(tmp_path / "out", grid, policies=["pf"], **BASE)
    assert counter.calls == 0 and not (tmp_path / "out").exists()


def test_the_fixed_options_reach_every_episode(tmp_path):
    outcome = sweep(
        tmp_path / "out",
        {"noise": [True, False]},
        policies=["pf"],
        overrides={"num_robots": 7},
        plots=False,
        **BASE,
    )
    assert outcome.result["fixed"] == {"num_robots": 7}
    settings = sweep_episode.SweepSettings("open", {"num_robots": 7}, 10, grid_keys=("noise",))
    env = sweep_episode.episode_env(settings, {"noise": False}, 0)
    assert len(env.possible_agents) == 7 and env.noise is False
    env.close()
    assert vform_env.EnvConfig.from_overrides(settings.options({"noise": True})).num_robots == 7


@pytest.mark.slow
def test_the_ray_backend_saves_the_rows_the_in_process_backend_computes(tmp_path):
    kwargs = {"policies": ["pf", "dmpc"], "seeds": [0, 1], "plots": False, **BASE}
    grid = {"sigma_pos": [0.0, 0.5]}
    here = sweep(tmp_path / "here", grid, **kwargs)
    there = sweep(tmp_path / "there", grid, backend="ray", **kwargs)
    assert there.result["backend"] == "ray" and there.ran == 8
    assert _without_timings(there.result["rows"]) == _without_timings(here.result["rows"])
