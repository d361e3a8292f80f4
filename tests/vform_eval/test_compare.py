"""``vform compare``: every policy on the same frozen entries, scored alike."""

from __future__ import annotations

import json

import pytest
from stable_baselines3 import PPO

import vform_env
from baselines.sb3 import AgentVecEnv
from vform_cli import compare_cmd
from vform_cli.main import build_parser, main
from vform_env import suites
from vform_eval.compare import aggregate, compare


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
    result = compare("smoke", policies, episodes=1, out=tmp_path, command="vform compare ...")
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

    saved = json.loads((tmp_path / "comparison.json").read_text())
    assert saved["rows"] == rows and saved["command"] == "vform compare ..."
    markdown = (tmp_path / "comparison.md").read_text()
    assert all(f"| {p} |" in markdown for p in ("dmpc", "pf", "random"))
    header = next(line for line in markdown.splitlines() if line.startswith("| policy |"))
    for line in markdown.splitlines():
        if line.startswith(("| policy |", "| dmpc |")):
            assert line.count("|") == len(result["metrics"]) + 2, header
    assert len(list(tmp_path.glob("bars_*.png"))) == len(result["metrics"])
    assert {p.name for p in tmp_path.glob("trajectories_*.png")} == {
        f"trajectories_{e.scenario}-{e.seed}.png" for e in entries
    }
    with pytest.raises(FileExistsError):
        compare("smoke", ["pf"], out=tmp_path)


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
        ["compare", "--suite", "smoke", "--policies", "pf, random", "--episodes", "1",
         "--max-steps", "8", "--out", str(tmp_path), "--no-plots", "--quiet"]
    )  # fmt: skip
    assert args.handler is compare_cmd.run
    assert compare_cmd.run(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["policies"]) == {"pf", "random"}
    saved = json.loads((tmp_path / "comparison.json").read_text())
    assert saved["max_steps"] == 8 and saved["command"].startswith("vform ")
    assert not list(tmp_path.glob("*.png"))
    assert parser.parse_args(["compare", "--out", "x"]).suite == "standard"
    with pytest.raises(SystemExit):
        parser.parse_args(["compare", "--out", "x", "--episodes", "0"])


def test_compare_through_the_vform_command(tmp_path, capsys):
    code = main(
        [
            "compare",
            "--suite",
            "smoke",
            "--policies",
            "dmpc,random",
            "--episodes",
            "1",
            "--max-steps",
            "10",
            "--out",
            str(tmp_path),
            "--no-plots",
            "--quiet",
        ]
    )
    assert code == 0
    rows = json.loads((tmp_path / "comparison.json").read_text())
    assert set(rows["policies"]) == {"dmpc", "random"}
    assert (
        main(["compare", "--suite", "smoke", "--policies", "magic", "--out", str(tmp_path / "x")])
        == 2
    )
    assert "unknown" in capsys.readouterr().err
