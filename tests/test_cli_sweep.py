"""``vform sweep``: the grid on the command line, one-line errors, the folder it writes and a
rerun that reuses it."""

from __future__ import annotations

import argparse
import json

import pytest
from support import file_tree
from support import one_line as _one_line

from vform_cli.main import main
from vform_cli.sweep_cmd import grid_axis, seed_list, split_values

BASE = ["sweep", "--scenario", "open", "--max-steps", "8", "--quiet", "--no-plots"]


def test_grid_values_are_parsed_like_set_values():
    assert grid_axis("sigma_pos=0,0.1, 0.2") == ("sigma_pos", [0, 0.1, 0.2])
    assert grid_axis("noise=true,false") == ("noise", [True, False])
    assert grid_axis("max_steps=null,20") == ("max_steps", [None, 20])
    assert grid_axis("weights=[1,2],[3,4]") == ("weights", [[1, 2], [3, 4]])
    assert split_values("'a,b',c") == ["'a,b'", "c"]
    assert seed_list("0-2") == [0, 1, 2]
    assert seed_list("0,3,5") == [0, 3, 5]
    assert seed_list("0-1,7") == [0, 1, 7]
    for bad in ("sigma_pos", "=1,2", "sigma_pos=", "sigma_pos=0,,1", "sigma_pos=1,"):
        with pytest.raises(argparse.ArgumentTypeError):
            grid_axis(bad)
    for bad in ("a", "2-1", "0,0", "1-", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            seed_list(bad)


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--grid", "siggma_pos=0,0.1"], "'siggma_pos' is not an env option (did you mean"),
        (["--grid", "sigma_pos=0,-1"], "grid cell sigma_pos=-1: sigma_pos must be"),
        (["--grid", "noise=1,0"], "grid cell noise=1: noise must be"),
        (["--grid", "sigma_pos="], "argument --grid: sigma_pos: no values"),
        (["--grid", "sigma_pos=0,,1"], "argument --grid: sigma_pos: an empty value"),
        (["--grid", "sigma_pos"], "argument --grid: expected KEY=V1,V2,..."),
        (["--grid", "sigma_pos=0", "--grid", "sigma_pos=1"], "--grid sigma_pos given more"),
        (["--grid", "sigma_pos=0,0.0"], "grid sigma_pos: the value 0.0 is given twice"),
        (["--grid", "sigma_pos=0", "--set", "sigma_pos=1"], "both swept (grid) and fixed"),
        (["--grid", "max_steps=5,9"], "max_steps is both swept (grid) and fixed"),
        (["--grid", "num_robots=3", "--robots", "4"], "both swept (grid) and fixed"),
        (["--grid", "sigma_pos=0", "--seed", "3-1"], "argument --seed: seed range"),
        (["--grid", "sigma_pos=0", "--policy", "dqn"], "unknown policy 'dqn'"),
        (["--grid", "sigma_pos=0", "--policy", "pf", "--dmpc", "horizon=3"], "--dmpc horizon"),
        (["--grid", "sigma_pos=0", "--scenario", "moon"], "unknown scenario 'moon'"),
        (["--grid", "sigma_pos=0", "--address", "auto"], "needs --backend ray"),
        ([], "give at least one --grid"),
        (["--grid", "noise=true", "--seed", "0-100000000"], "more than 100,000 seeds"),
        (["--grid", "noise=true", "--seed", "0-99999999999999999999"], "[0, 2**63 - 1]"),
        (
            [
                "--grid",
                "sigma_pos=" + ",".join(str(i / 1000) for i in range(40)),
                "--grid",
                "sigma_theta_deg=" + ",".join(str(i / 10) for i in range(40)),
                "--grid",
                "spacing=" + ",".join(str(2 + i / 100) for i in range(40)),
            ],
            "40 x 40 x 40 = 64,000 cells, more than MAX_CELLS",
        ),
    ],
)
def test_bad_input_is_one_line_before_any_episode(capsys, tmp_path, extra, expected):
    out = tmp_path / "sweep"
    argv = [*BASE, "--policy", "pf", *extra, "--out", str(out)]
    try:
        status = main(argv)
    except SystemExit as exit_:  # argparse's own errors
        status = exit_.code
    _one_line(capsys, status, expected)
    assert not out.exists()


def test_a_sweep_then_a_rerun_that_reuses_it(capsys, tmp_path):
    out = tmp_path / "sweep"
    argv = [*BASE, "--policy", "pf,random", "--grid", "sigma_pos=0,0.3"]
    argv += ["--grid", "noise=true,false", "--seed", "0-1", "--out", str(out)]
    assert main(argv) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["episodes"] == 16 and summary["ran"] == 16 and summary["reused"] == 0
    assert set(summary["policies"]) == {"pf", "random"}
    assert "0 of 16 episodes already" in captured.err
    result = json.loads((out / "sweep.json").read_text())
    assert result["command"].startswith("vform ") and result["grid"] == {
        "sigma_pos": [0, 0.3],
        "noise": [True, False],
    }
    assert len(result["rows"]) == 16 and (out / "sweep.md").is_file()
    cells = file_tree(out / "cells")
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["reused"] == 16
    assert "16 of 16 episodes already" in captured.err
    assert file_tree(out / "cells") == cells
    # Other settings into the same folder: refused, one line, nothing touched.
    before = file_tree(out)
    _one_line(capsys, main([*argv, "--set", "v_max=0.9"]), "was run with other settings")
    assert file_tree(out) == before
    assert main([*argv, "--set", "v_max=0.9", "--overwrite"]) == 0
    assert json.loads(capsys.readouterr().out)["ran"] == 16


def test_a_folder_vform_sweep_did_not_write_is_refused_untouched(capsys, tmp_path):
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "chapter1.tex").write_text("\\section{Intro}")
    before = file_tree(tmp_path)
    for extra in ([], ["--overwrite"]):
        argv = [*BASE, "--policy", "pf", "--grid", "sigma_pos=0", "--out", str(out), *extra]
        _one_line(capsys, main(argv), "it is not a vform sweep folder")
    assert file_tree(tmp_path) == before
