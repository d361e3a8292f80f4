"""A trained model meets only the env it was trained for: its ``train.json`` records every
EnvConfig field, and an env built otherwise is refused with the list of differences
(``allow_mismatch`` overrides it); unknown provenance gives a warning."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

import vform_env
from baselines.provenance import EnvMismatchError, ProvenanceWarning
from baselines.sb3 import SB3Policy
from baselines.train import train
from vform_cli.main import main
from vform_env import EnvConfig, suites
from vform_eval.compare import compare
from vform_eval.policies import make_policy

TINY_PPO = {"n_steps": 32, "batch_size": 80, "n_epochs": 2}
# Trained with a non-default observation radius (compared) and collision weight (not).
TRAINED = {"obs_radius": 5.0, "collision": 20.0}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo")
    train("ppo", "open", 160, 0, out, n_envs=1, max_steps=40, overrides=TRAINED,
          hyperparameters=TINY_PPO, checkpoint_every=160, progress=False)  # fmt: skip
    return out


def _env(**overrides):
    return vform_env.parallel_env("open", **{"max_steps": 20} | overrides)


def _copy(trained, tmp_path, summary=None):
    """The model alone in a new folder, with ``summary`` as its train.json (if any)."""
    shutil.copy(trained / "model.zip", tmp_path / "model.zip")
    if summary is not None:
        (tmp_path / "train.json").write_text(json.dumps(summary))
    return f"ppo:{tmp_path / 'model.zip'}"


def test_train_json_records_every_env_option_as_resolved(trained):
    options = json.loads((trained / "train.json").read_text())["env_options"]
    assert set(options) == set(EnvConfig.field_names())
    assert options["obs_radius"] == 5.0 and options["collision"] == 20.0
    # The fields the scenario fills in are recorded as flown, not as None.
    assert options["num_robots"] == 5 and options["leader_index"] == 2
    assert options["noise"] is True and options["spacing"] == 2.0
    assert options["max_steps"] == 40


def test_the_training_options_are_accepted_under_any_cap_and_reward_weights(trained):
    env = _env(obs_radius=5.0, max_steps=7, collision=1.0, formation=3.0, goal_tolerance=2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ProvenanceWarning)
        policy = make_policy(f"ppo:{trained}", env)
    assert isinstance(policy, SB3Policy)


@pytest.mark.parametrize(
    ("now", "differences"),
    [
        ({}, ["obs_radius: 5.0 trained vs 6.0 now"]),
        ({"obs_radius": 5.0, "v_max": 0.5}, ["v_max: 1.0 trained vs 0.5 now"]),
        # The leader is the middle robot: robot_3 of 7.
        (
            {"obs_radius": 5.0, "num_robots": 7},
            ["num_robots: 5 trained vs 7 now", "leader_index: 2 trained vs 3 now"],
        ),
        ({"obs_radius": 5.0, "noise": False}, ["noise: True trained vs False now"]),
        (
            {"v_max": 0.8, "sigma_pos": 0.05, "dt": 0.05},
            [
                "obs_radius: 5.0 trained vs 6.0 now",
                "v_max: 1.0 trained vs 0.8 now",
                "sigma_pos: 0.01 trained vs 0.05 now",
                "dt: 0.1 trained vs 0.05 now",
            ],
        ),
    ],
)
def test_other_env_options_are_refused_with_every_difference_unless_allowed(
    trained, now, differences
):
    env = _env(**now)
    with pytest.raises(EnvMismatchError) as error:
        make_policy(f"ppo:{trained}", env)
    message = str(error.value)
    assert len(message.splitlines()) == 1 and "--allow-mismatch" in message
    assert "train.json" in message
    for difference in differences:
        assert difference in message, message
    assert message.count(" trained vs ") == len(differences)  # reward weights, caps: not
    with pytest.warns(ProvenanceWarning, match=differences[0].split(":")[0]):
        policy = make_policy(f"ppo:{trained}", env, allow_mismatch=True)
    observations, infos = env.reset(seed=0)
    actions = policy.act(observations, infos)
    assert list(actions) == env.possible_agents
    assert all(v.shape == (3,) and np.isfinite(v).all() for v in actions.values())


def test_a_different_observation_shape_stays_refused_even_when_allowed(trained):
    env = _env(obs_radius=5.0, obs_sectors=8)
    with pytest.raises(EnvMismatchError, match="obs_sectors: 16 trained vs 8 now"):
        make_policy(f"ppo:{trained}", env)
    with pytest.raises(ValueError, match="observation shape"):
        make_policy(f"ppo:{trained}", env, allow_mismatch=True)


def test_a_checkpoint_is_checked_against_its_run_folder(trained):
    checkpoint = trained / "checkpoints" / "ppo_160_steps.zip"
    with pytest.raises(EnvMismatchError, match="obs_radius"):
        make_policy(f"ppo:{checkpoint}", _env())
    assert isinstance(make_policy(f"ppo:{checkpoint}", _env(obs_radius=5.0)), SB3Policy)


def test_a_model_without_train_json_warns_and_drives(trained, tmp_path):
    spec = _copy(trained, tmp_path)
    with pytest.warns(ProvenanceWarning, match="no train.json"):
        policy = make_policy(spec, _env())
    assert isinstance(policy, SB3Policy)


def test_compare_warns_once_per_model_over_every_entry(trained, tmp_path):
    spec = _copy(trained, tmp_path)  # no train.json
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = compare("smoke", [spec], max_steps=2, overrides={"obs_radius": 5.0})
    assert len(result["entries"]) > 1
    provenance = [w for w in caught if issubclass(w.category, ProvenanceWarning)]
    assert len(provenance) == 1 and "no train.json" in str(provenance[0].message)


def test_an_old_train_json_still_refuses_what_it_knows(trained, tmp_path):
    summary = json.loads((trained / "train.json").read_text())
    del summary["env_options"]  # as written before env options were recorded
    spec = _copy(trained, tmp_path, summary)
    with pytest.raises(EnvMismatchError, match=r"obs_radius: 5\.0 trained vs 6\.0 now"):
        make_policy(spec, _env())
    # v_max was not an override then: unknown, so warned about, not refused.
    with pytest.warns(ProvenanceWarning, match="predates env_options"):
        make_policy(spec, _env(obs_radius=5.0, v_max=0.5))


def test_a_train_json_with_renamed_options_is_read_under_the_new_names(trained, tmp_path):
    summary = json.loads((trained / "train.json").read_text())
    options = summary["env_options"]
    options["local_radius"] = options.pop("obstacle_filter_radius")  # as written before v0.1
    spec = _copy(trained, tmp_path, summary)
    assert isinstance(make_policy(spec, _env(obs_radius=5.0)), SB3Policy)
    with pytest.raises(EnvMismatchError, match=r"obstacle_filter_radius: 6\.0 trained vs 7\.0"):
        make_policy(spec, _env(obs_radius=5.0, obstacle_filter_radius=7.0))


@pytest.mark.parametrize("recorded", [None, [None, 0.25]])
def test_a_length_scale_recorded_before_it_was_resolved_reads_as_1(trained, tmp_path, recorded):
    # Before env.options, an env at the paper's scale recorded length_scale None (the
    # scenario's); a suite with a scaled task recorded [None, 0.25].
    summary = json.loads((trained / "train.json").read_text())
    summary["env_options"]["length_scale"] = recorded
    spec = _copy(trained, tmp_path, summary)
    assert isinstance(make_policy(spec, _env(obs_radius=5.0)), SB3Policy)
    with pytest.raises(EnvMismatchError, match=r"length_scale: .* trained vs 2\.0 now"):
        make_policy(spec, _env(obs_radius=5.0, length_scale=2.0))


def test_an_option_that_varied_over_a_suite_accepts_any_of_its_values(trained, tmp_path):
    summary = json.loads((trained / "train.json").read_text())
    summary["env_options"]["spacing"] = [2.0, 2.5]
    spec = _copy(trained, tmp_path, summary)
    assert isinstance(make_policy(spec, _env(obs_radius=5.0, spacing=2.5)), SB3Policy)
    with pytest.raises(EnvMismatchError, match=r"spacing: \[2.0, 2.5\] trained vs 3.0 now"):
        make_policy(spec, _env(obs_radius=5.0, spacing=3.0))


def test_compare_refuses_before_any_episode_and_allow_mismatch_overrides(trained, tmp_path):
    entry = suites.suite("smoke")[0]  # open/0: what the model was trained on
    policies = ["pf", f"ppo:{trained}"]
    out = tmp_path / "cmp"
    with pytest.raises(EnvMismatchError, match=r"obs_radius: 5\.0 trained vs 6\.0 now"):
        compare([entry], policies, max_steps=4, out=out, plots=False)
    assert not out.exists()
    same = compare([entry], policies, max_steps=4, overrides={"obs_radius": 5.0})
    assert {row["policy"] for row in same["rows"]} == set(policies)
    with pytest.warns(ProvenanceWarning, match="obs_radius"):
        allowed = compare([entry], policies, max_steps=4, out=out, plots=False,
                          allow_mismatch=True)  # fmt: skip
    assert allowed["allow_mismatch"] is True
    assert json.loads((out / "comparison.json").read_text())["allow_mismatch"] is True


def test_vform_compare_lists_the_differences_and_takes_allow_mismatch(trained, tmp_path, capsys):
    argv = ["compare", "--suite", "smoke", "--policy", f"ppo:{trained}", "--max-steps", "3",
            "--out", str(tmp_path / "cmp"), "--no-plots", "--quiet"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "obs_radius: 5.0 trained vs 6.0 now" in err, err
    assert not (tmp_path / "cmp").exists()
    assert main([*argv, "--allow-mismatch"]) == 0
    assert (tmp_path / "cmp" / "comparison.json").is_file()
    # The differences are still told, on one line of their own.
    warned = [line for line in capsys.readouterr().err.splitlines() if "obs_radius" in line]
    assert len(warned) == 1 and warned[0].startswith("vform compare: warning: "), warned
