"""``vform compare``: every policy on the same frozen entries, scored alike."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest
from stable_baselines3 import PPO
from support import file_tree as _tree

import vform_env
from baselines.sb3 import AgentVecEnv
from vform_cli import compare_cmd
from vform_cli.main import build_parser, main
from vform_env import suites
from vform_eval import compare as compare_module
from vform_eval.compare import aggregate, compare, comparison_refusal
from vform_eval.safe_output import OutputFolderError

# comparison.json's keys, in order: what the format has been (and stays).
COMPARISON_KEYS = [
    "suite",
    "entries",
    "policies",
    "episodes_per_entry",
    "max_steps",
    "env_overrides",
    "allow_mismatch",
    "solver",
    "dmpc",
    "command",
    "backend",
    "metrics",
    "aggregates",
    "per_entry",
    "rows",
]


@pytest.fixture(scope="module")
def untrained_ppo(tmp_path_factory):
    """A PPO model with random weights, enough to exercise the ppo:PATH row."""
    path = tmp_path_factory.mktemp("ppo") / "model.zip"
    venv = AgentVecEnv([lambda: vform_env.parallel_env("open", max_steps=10)])
    PPO("MlpPolicy", venv, seed=0, device="cpu").save(path)
    venv.close()
    return path


def test_compare_on_the_smoke_suite_writes_every_row_and_plot(tmp_path, untrained_ppo):
    policies = ["dmpc", "pf", "random", f"ppo:{untrained_ppo}"]
    entries = suites.suite("smoke")
    out = tmp_path / "cmp"
    result = compare("smoke", policies, episodes=1, out=out, command="vform compare ...")
    rows = result["rows"]
    assert {(r["policy"], r["entry"]) for r in rows} == {
        (p, e.label) for p in policies for e in entries
    }
    seeds = {e.label: e.seed for e in entries}
    assert all(r["steps"] == 150 and r["seed"] == seeds[r["entry"]] for r in rows)
    assert [e["content_hash"] for e in result["entries"]] == [e.content_hash for e in entries]
    agg = result["aggregates"]
    assert agg["dmpc"]["collisions"]["mean"] < agg["random"]["collisions"]["mean"]
    assert agg["dmpc"]["mean_pos_error"]["mean"] < agg["pf"]["mean_pos_error"]["mean"]
    assert agg["dmpc"]["mean_pos_error"]["n"] == len(entries)
    assert agg["dmpc"]["mean_pos_error"]["ci95"] is not None
    assert all(r["compute_time_per_step_s"] > 0 for r in rows)

    saved = json.loads((out / "comparison.json").read_text())
    assert saved["rows"] == rows and saved["command"] == "vform compare ..."
    assert list(saved) == COMPARISON_KEYS  # the content of comparison.json, as before
    markdown = (out / "comparison.md").read_text()
    assert all(f"| {p} |" in markdown for p in ("dmpc", "pf", "random"))
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| policy |"))
    table = lines[start : lines.index("", start)]  # the metrics table, up to its blank line
    for line in table:
        assert line.count("|") == len(result["metrics"]) + 2, table[0]
    assert len(table) == 2 + len(policies)
    # Then the DMPC's traffic (the only policy here that has any) in a table of its own.
    extras = lines[lines.index("", start) + 1 :]
    assert extras[0].startswith("| policy | messages / step")
    assert [line.split(" | ")[0] for line in extras[2:3]] == ["| dmpc"]
    assert len(list(out.glob("bars_*.png"))) == len(result["metrics"])
    assert {p.name for p in out.glob("trajectories_*.png")} == {
        f"trajectories_{e.scenario}-{e.seed}.png" for e in entries
    }
    assert comparison_refusal(out) is None  # what it wrote, it may replace
    assert [p.name for p in tmp_path.iterdir()] == ["cmp"]  # no staging folder left
    with pytest.raises(FileExistsError):
        compare("smoke", ["pf"], out=out)


def test_episodes_use_consecutive_seeds_and_the_cap():
    entry = suites.suite("smoke")[2]
    result = compare([entry], ["random", "pf"], episodes=2, max_steps=12)
    rows = result["rows"]
    assert [(r["policy"], r["seed"], r["steps"]) for r in rows] == [
        ("random", entry.seed, 12),
        ("pf", entry.seed, 12),
        ("random", entry.seed + 1, 12),
        ("pf", entry.seed + 1, 12),
    ]
    # Different seeds are different episodes (random actions and noise).
    assert rows[0]["mean_pos_error"] != rows[2]["mean_pos_error"]
    assert result["per_entry"]["pf"][entry.label]["mean_pos_error"]["n"] == 2


def test_rows_carry_traffic_and_shield_interventions_where_a_policy_has_them(tmp_path):
    entry = suites.suite("smoke")[3]  # paper: obstacles within reach of the random V
    out = tmp_path / "cmp"
    policies = ["random", "random+shield", "dmpc-jacobi"]
    result = compare([entry], policies, max_steps=25, out=out, plots=False)
    rows = {r["policy"]: r for r in result["rows"]}
    assert rows["random"]["shield_changed_fraction"] is None
    assert rows["random"]["messages_per_step"] is None
    assert 0 < rows["random+shield"]["shield_changed_fraction"] <= 1
    assert rows["dmpc-jacobi"]["rounds_per_step"] == 1.0  # every robot solves at once
    assert rows["dmpc-jacobi"]["messages_per_step"] > 0
    table = (out / "comparison.md").read_text()
    assert "commands the shield changed" in table


def test_aggregate_intervals():
    rows = [
        {key: value for key in ("mean_pos_error", "max_pos_error") for value in [v]}
        | {"goal_reached": g, "time_to_goal_s": t}
        for v, g, t in ((1.0, True, 10.0), (2.0, False, None), (3.0, True, 20.0))
    ]
    for row in rows:
        for key in ("mean_abs_heading_error_deg", "collisions", "min_clearance",
                    "control_effort", "compute_time_per_step_s", "mean_reward"):  # fmt: skip
            row[key] = None
    agg = aggregate(rows)
    assert agg["mean_pos_error"]["mean"] == 2.0
    assert agg["mean_pos_error"]["ci95"] == pytest.approx(4.302653 * 1.0 / 3**0.5, rel=1e-5)
    assert agg["time_to_goal_s"]["n"] == 2 and agg["time_to_goal_s"]["mean"] == 15.0
    assert agg["goal_reached"]["mean"] == pytest.approx(2 / 3)
    assert 0 < agg["goal_reached"]["ci95"] < 1
    assert agg["collisions"] == {"n": 0, "mean": None, "std": None, "ci95": None}


@pytest.mark.parametrize(
    ("policies", "message"),
    [
        (["dmpc", "telepathy"], "unknown policy"),
        (["ppo"], "give the saved model"),
        (["pf", "pf"], "listed twice"),
        ([], "at least one policy"),
    ],
)
def test_bad_policies_fail_before_any_episode(policies, message):
    with pytest.raises(ValueError, match=message):
        compare("smoke", policies)


@pytest.mark.parametrize("key", ["num_robots", "spacing", "half_angle_deg", "leader_index"])
def test_formation_overrides_are_refused_on_frozen_entries(tmp_path, key):
    value = {"num_robots": 9, "spacing": 3.0, "half_angle_deg": 30.0, "leader_index": 1}[key]
    with pytest.raises(ValueError, match=f"{key}.*change the formation"):
        compare("smoke", ["pf"], overrides={key: value}, out=tmp_path / "cmp")
    assert not (tmp_path / "cmp").exists()


def test_compare_command(tmp_path, capsys):
    parser = build_parser()
    args = parser.parse_args(
        ["compare", "--suite", "smoke", "--policy", "pf, random", "--episodes", "1",
         "--max-steps", "8", "--out", str(tmp_path / "cmp"), "--no-plots", "--quiet"]
    )  # fmt: skip
    assert args.handler is compare_cmd.run
    assert compare_cmd.run(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["policies"]) == {"pf", "random"}
    saved = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    assert saved["max_steps"] == 8 and saved["command"].startswith("vform ")
    assert not list((tmp_path / "cmp").glob("*.png"))
    # None: the standard suite, unless --map names a map instead (and then --suite is refused).
    assert parser.parse_args(["compare", "--out", "x"]).suite is None
    with pytest.raises(SystemExit):
        parser.parse_args(["compare", "--out", "x", "--episodes", "0"])


def test_compare_through_the_vform_command(tmp_path, capsys):
    code = main(
        [
            "compare",
            "--suite",
            "smoke",
            "--policy",
            "dmpc,random",
            "--episodes",
            "1",
            "--max-steps",
            "10",
            "--out",
            str(tmp_path / "cmp"),
            "--no-plots",
            "--quiet",
        ]
    )
    assert code == 0
    rows = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    assert set(rows["policies"]) == {"dmpc", "random"}
    assert (
        main(["compare", "--suite", "smoke", "--policy", "magic", "--out", str(tmp_path / "x")])
        == 2
    )
    assert "unknown" in capsys.readouterr().err


@pytest.fixture()
def no_episode(monkeypatch):
    """Makes `vform compare` fail loudly if it ever gets as far as an episode."""

    def started(*args, **kwargs):
        raise AssertionError("an episode started before the output folder was checked")

    monkeypatch.setattr(compare_module, "run_episode", started)


ENTRY = suites.suite("smoke")[0]
CLI = ["compare", "--suite", "smoke", "--policy", "random", "--max-steps", "3", "--quiet"]


def _small(out, **kwargs):
    return compare([ENTRY], ["random"], max_steps=3, out=out, **kwargs)


def _one_line(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_a_folder_of_someone_elses_files_is_never_written(tmp_path, capsys, no_episode):
    # echo NOTES > cmp/comparison.md; vform compare --suite smoke ... --out cmp
    cmp = tmp_path / "cmp"
    cmp.mkdir()
    (cmp / "comparison.md").write_text("NOTES\n")
    (cmp / "bars_mean_pos_error.png").write_bytes(b"my own chart")
    before = _tree(tmp_path)
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        _small(cmp)
    with pytest.raises(OutputFolderError, match="not a vform comparison folder"):
        _small(cmp, overwrite=True)
    assert "already exists" in _one_line(capsys, [*CLI, "--out", str(cmp)])
    err = _one_line(capsys, [*CLI, "--out", str(cmp), "--overwrite"])
    assert "not a vform comparison folder" in err, err
    # A comparison.json of someone else's does not make the folder vform's.
    (cmp / "comparison.json").write_text('{"suite": "mine", "policies": [], "rows": []}')
    before = _tree(tmp_path)
    with pytest.raises(OutputFolderError, match="not a vform comparison folder"):
        _small(cmp, overwrite=True)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    ("out", "message"),
    [
        (".", "it is the current directory"),
        ("..", "it is a parent of the current directory"),
        ("{tmp}", "it is a parent of the current directory"),
        ("{tmp}/home", "it is the home directory"),
        ("~", "the shell did not expand"),
        ("{tmp}/link", "it is a symbolic link"),
        ("{tmp}/a_file.txt", "it is a file, not a comparison folder"),
        ("/", "it is the filesystem root"),
    ],
)
def test_protected_folders_are_refused_before_any_episode(
    tmp_path, monkeypatch, capsys, no_episode, out, message
):
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "thesis.tex").write_text("\\section{Results}\n")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "comparison.md").write_text("mine\n")
    monkeypatch.chdir(tmp_path / "work")
    (tmp_path / "a_file.txt").write_text("not a folder\n")
    (tmp_path / "link").symlink_to(tmp_path / "home", target_is_directory=True)
    before = _tree(tmp_path)
    for overwrite in ([], ["--overwrite"]):
        err = _one_line(capsys, [*CLI, "--out", out.format(tmp=tmp_path), *overwrite])
        assert message in err, err
    assert _tree(tmp_path) == before


def test_a_comparison_folder_is_replaced_whole_and_only_if_it_is_vforms(tmp_path):
    cmp = tmp_path / "cmp"
    first = _small(cmp)
    assert (cmp / "trajectories_open-0.png").is_file()
    (cmp / "my_notes.txt").write_text("mine\n")
    before = _tree(tmp_path)
    with pytest.raises(OutputFolderError, match=r"files vform did not write \(my_notes.txt\)"):
        _small(cmp, overwrite=True, plots=False)
    assert _tree(tmp_path) == before
    (cmp / "my_notes.txt").unlink()
    second = _small(cmp, overwrite=True, plots=False, command="second")
    # The old folder is gone whole (its figures too), the new one is what compare returned.
    assert sorted(p.name for p in cmp.iterdir()) == ["comparison.json", "comparison.md"]
    saved = json.loads((cmp / "comparison.json").read_text())
    assert saved == json.loads(json.dumps(second)) and saved["command"] == "second"
    assert first["command"] is None
    assert [p.name for p in tmp_path.iterdir()] == ["cmp"]


def test_a_failure_while_writing_keeps_the_old_comparison(tmp_path, monkeypatch, capsys):
    cmp = tmp_path / "cmp"
    _small(cmp)
    before = _tree(tmp_path)

    def full(path, *args, **kwargs):
        Path(path).write_bytes(b"half a chart")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(compare_module, "plot_bars", full)
    err = _one_line(capsys, [*CLI, "--out", str(cmp), "--overwrite"])
    assert "No space left on device" in err, err
    assert _tree(tmp_path) == before  # the old one intact, no partial left


def test_a_name_too_long_for_the_staging_name_is_refused_first(tmp_path, capsys, no_episode):
    err = _one_line(capsys, [*CLI, "--out", str(tmp_path / ("c" * 240))])
    assert "give a name of at most" in err, err
    assert list(tmp_path.iterdir()) == []


def test_an_empty_folder_is_taken_with_overwrite(tmp_path):
    cmp = tmp_path / "cmp"
    cmp.mkdir()
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        _small(cmp, plots=False)
    _small(cmp, plots=False, overwrite=True)
    assert sorted(p.name for p in cmp.iterdir()) == ["comparison.json", "comparison.md"]
