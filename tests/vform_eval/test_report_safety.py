"""``vform report`` never writes where it should not: a run folder's links to a user's files
are refused and the files come through byte-identical; a folder that holds a copy of a
``run.npz`` beside its owner's own ``table2.md`` and ``metrics.json`` is reported only with
``--out``; a full disk leaves no partial figure. And what it reads it checks: a run.npz of
NaN solve times, an all-occupied or non-bool grid, a ``meta.json`` with NaN or poses of
1e308 are each one line and exit 2."""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from support import file_tree, one_line

import vform_env
from baselines.classic import PotentialFieldPolicy
from vform_cli.main import main
from vform_eval.rollout import record_episode
from vform_eval.run_folder import save_run


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> Path:
    env = vform_env.parallel_env("cluttered", max_steps=8, noise=False)
    out = tmp_path_factory.mktemp("report") / "run"
    save_run(record_episode(env, PotentialFieldPolicy(env), seed=0), out)
    return out


@pytest.fixture()
def run(good_run, tmp_path) -> Path:
    folder = tmp_path / "run"
    shutil.copytree(good_run, folder)
    return folder


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "run.npz") as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("name", ["table2.md", "trajectories.png", "metrics.json"])
def test_a_link_in_a_run_folder_is_refused_and_its_target_kept(run, tmp_path, capsys, name):
    thesis = tmp_path / "thesis.tex"
    thesis.write_text("\\chapter{Results}\n")
    (run / name).unlink()
    (run / name).symlink_to(thesis)
    before = file_tree(tmp_path)
    one_line(capsys, main(["report", str(run)]), f"its {name} is a symbolic link")
    assert file_tree(tmp_path) == before


def test_a_users_folder_is_reported_only_with_out(good_run, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(good_run / "run.npz", mine / "run.npz")
    (mine / "table2.md").write_text("my own table\n")
    (mine / "metrics.json").write_text('{"mine": true}\n')
    before = file_tree(mine)
    one_line(capsys, main(["report", str(mine)]), "--out")
    assert file_tree(mine) == before
    assert main(["report", str(mine), "--out", str(tmp_path / "report")]) == 0
    capsys.readouterr()
    assert file_tree(mine) == before
    assert json.loads((tmp_path / "report" / "metrics.json").read_text())["robots"]


def test_a_run_folder_is_reported_in_place(run, capsys):
    (run / "metrics.json").unlink()
    assert main(["report", str(run)]) == 0
    capsys.readouterr()
    assert (run / "metrics.json").is_file()


def test_a_full_disk_leaves_no_partial_figure(run, monkeypatch, capsys):
    before = file_tree(run)

    def full(handle):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    assert main(["report", str(run)]) != 0
    capsys.readouterr()
    # Every file is the old one or absent; no hidden temporary is left.
    after = file_tree(run)
    assert set(after) <= set(before) and all(after[k] == before[k] for k in after)


def _damaged(run: Path, change) -> Path:
    arrays = _arrays(run)
    change(arrays)
    np.savez_compressed(run / "run.npz", **arrays)
    return run


def _nan_solves(arrays):
    arrays["solve_time"] = np.full(arrays["solve_time"].shape, np.nan)
    arrays["iterations"] = np.ones_like(arrays["iterations"])


def _occupied(arrays):
    arrays["grid"] = np.ones_like(arrays["grid"])


def _not_bool(arrays):
    arrays["grid"] = arrays["grid"].astype(np.uint8)


def _huge(arrays):
    arrays["poses"] = arrays["poses"].copy()
    arrays["poses"][1, 0, 0] = 1e308


@pytest.mark.parametrize(
    ("change", "fault"),
    [
        (_nan_solves, "solve_time is NaN throughout"),
        (_occupied, "every cell is occupied"),
        (_not_bool, "grid must be a bool array"),
        (_huge, "poses is 1e+308"),
    ],
    ids=["nan-solve-times", "all-occupied", "non-bool-grid", "poses-1e308"],
)
def test_a_record_no_episode_could_have_is_one_line(run, capsys, change, fault):
    before = file_tree(_damaged(run, change))
    line = one_line(capsys, main(["report", str(run)]), fault)
    assert str(run / "run.npz") in line
    assert file_tree(run) == before


def test_a_meta_json_with_nan_names_the_file(run, capsys):
    meta = run / "meta.json"
    meta.write_text(meta.read_text().replace("{", '{"bad": NaN,', 1))
    line = one_line(capsys, main(["report", str(run)]), "NaN is not a JSON number")
    assert str(meta) in line


def test_a_meta_json_nested_5000_deep_is_one_line(run, tmp_path, capsys):
    meta = run / "meta.json"
    meta.write_text('{"a": ' + "[" * 5000 + "]" * 5000 + "}")
    # In place it is refused as unmarked; read for --out, it is named as too deep.
    one_line(capsys, main(["report", str(run)]), "marker")
    line = one_line(capsys, main(["report", str(run), "--out", str(tmp_path / "o")]), str(meta))
    assert "nested" in line
