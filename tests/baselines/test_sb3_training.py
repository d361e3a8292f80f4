"""Training through the adapter: a smoke run, save/load, checkpoints and resume, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

import vform_env
from baselines.sb3 import SB3Policy
from baselines.train import train
from vform_cli import train_cmd
from vform_cli.main import build_parser
from vform_eval.policies import make_policy

# Tiny rollouts so that a few hundred transitions make several updates.
TINY_PPO = {"n_steps": 32, "batch_size": 80, "n_epochs": 2}
TINY_SAC = {"learning_starts": 50, "buffer_size": 2_000, "batch_size": 32}


def _observations(seed: int = 0):
    env = vform_env.parallel_env("open", max_steps=50)
    observations, infos = env.reset(seed=seed)
    for _ in range(5):
        observations, _, _, _, infos = env.step({a: np.full(3, 0.3) for a in env.agents})
    return env, observations, infos


def test_ppo_smoke_run_saves_a_model_that_reloads_to_identical_actions(tmp_path):
    result = train(
        "ppo",
        "open",
        320,
        seed=1,
        out_dir=tmp_path,
        n_envs=1,
        max_steps=40,
        hyperparameters=TINY_PPO,
        progress=False,
    )
    assert result.model_path == tmp_path / "model.zip" and result.model_path.is_file()
    assert result.model.num_timesteps >= 320
    summary = json.loads((tmp_path / "train.json").read_text())
    assert summary["algo"] == "ppo" and summary["scenario"] == "open" and summary["seed"] == 1
    assert summary["num_agents"] == 5 and summary["max_steps"] == 40
    assert summary["hyperparameters"]["n_steps"] == 32 and summary["wall_time_s"] > 0
    assert summary["tasks"][0]["content_hash"]
    assert any((tmp_path / "tb").rglob("events.out.tfevents.*"))

    env, observations, infos = _observations()
    policy = make_policy(f"ppo:{result.model_path}", env)
    assert isinstance(policy, SB3Policy)
    matrix = np.stack([observations[a] for a in env.possible_agents])
    # Normalised actions: fractions of the env's box, scaled to it before they are sent.
    assert summary["actions"] == "normalised" and policy.actions == "normalised"
    expected, _ = result.model.predict(matrix, deterministic=True)
    expected = expected * env.action_space("robot_0").high
    actions = policy.act(observations, infos)
    assert list(actions) == env.possible_agents
    np.testing.assert_array_equal(np.stack(list(actions.values())), expected)
    # One protocol, act(); SB3's own predict, with SB3's signature, stays on the model.
    assert not hasattr(policy, "predict")
    # A folder works as the path too; the actions stay inside the box.
    again = SB3Policy.load("ppo", tmp_path, env).act(observations, infos)
    for agent, action in again.items():
        np.testing.assert_array_equal(action, actions[agent])
        assert env.action_space(agent).contains(action)


def test_resume_from_a_checkpoint_continues_the_timestep_count(tmp_path):
    first = train(
        "ppo",
        "suite:smoke",
        320,
        seed=0,
        out_dir=tmp_path,
        n_envs=1,
        max_steps=30,
        hyperparameters=TINY_PPO,
        checkpoint_every=160,
        progress=False,
    )
    checkpoints = sorted((tmp_path / "checkpoints").glob("ppo_*_steps.zip"))
    assert [c.name for c in checkpoints] == ["ppo_160_steps.zip", "ppo_320_steps.zip"]
    # The learning reward reaches SB3 unscaled: there are no reward statistics to keep.
    assert first.summary["reward_scaling"] is None
    assert not list((tmp_path / "checkpoints").glob("*vecnormalize*"))
    assert first.summary["suite"] == "smoke" and len(first.summary["tasks"]) == 4
    with pytest.raises(FileExistsError):
        train("ppo", "open", 320, 0, tmp_path, n_envs=1, progress=False)
    resumed = train(
        "ppo",
        "suite:smoke",
        640,
        seed=0,
        out_dir=tmp_path,
        n_envs=1,
        resume=checkpoints[0],
        max_steps=30,
        hyperparameters=TINY_PPO,
        checkpoint_every=160,
        progress=False,
    )
    assert resumed.summary["resumed_at_timesteps"] == 160
    assert resumed.summary["previous"]["num_timesteps"] == 320
    assert resumed.model.num_timesteps == 640
    saved = SB3Policy.load("ppo", tmp_path / "model.zip", _observations()[0])
    assert saved.model.num_timesteps == 640
    assert (tmp_path / "checkpoints" / "ppo_480_steps.zip").is_file()


def test_sac_smoke_run_keeps_its_replay_buffer_for_resume(tmp_path):
    result = train(
        "sac",
        "corridor",
        150,
        seed=0,
        out_dir=tmp_path,
        n_envs=1,
        max_steps=40,
        hyperparameters=TINY_SAC,
        checkpoint_every=100,
        progress=False,
    )
    assert result.model.num_timesteps >= 150
    buffer = tmp_path / "checkpoints" / "sac_replay_buffer_100_steps.pkl"
    assert buffer.is_file()
    # SB3 pickles replay buffers: loaded only on trust (train_freq comes from train.json).
    resumed = train(
        "sac",
        "corridor",
        200,
        seed=0,
        out_dir=tmp_path,
        n_envs=1,
        resume=tmp_path / "checkpoints" / "sac_100_steps.zip",
        max_steps=40,
        hyperparameters=TINY_SAC,
        progress=False,
        trust_pickle=True,
    )
    assert resumed.model.num_timesteps == 200
    # Env steps of 5 robots: this run adds (200 - 100) / 5 = 20 by itself; the loaded buffer
    # holds the first run's ~20 more (without it, the size would be 20 exactly).
    assert resumed.model.replay_buffer.size() > (200 - 100) // 5 + 10
    env, observations, infos = _observations()
    actions = make_policy(f"sac:{tmp_path / 'model.zip'}", env).act(observations, infos)
    assert all(env.action_space(a).contains(v) for a, v in actions.items())


def test_bad_training_requests_fail_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="unknown algorithm"):
        train("dqn", "open", 100, 0, tmp_path)
    with pytest.raises(ValueError, match="unknown scenario or suite"):
        train("ppo", "atlantis", 100, 0, tmp_path)
    with pytest.raises(ValueError, match="sigma_pos"):
        train("ppo", "open", 100, 0, tmp_path, overrides={"sigma_pos": -1.0})
    with pytest.raises(FileNotFoundError):
        train("ppo", "open", 100, 0, tmp_path, resume=tmp_path / "nope.zip")
    with pytest.raises(ValueError, match="bad ppo hyperparameters"):
        train("ppo", "open", 100, 0, tmp_path, n_envs=1, hyperparameters={"warp": 9})
    env = _observations()[0]
    with pytest.raises(FileNotFoundError):
        make_policy(f"ppo:{tmp_path / 'missing.zip'}", env)
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a zip archive, so not an SB3 model"):
        make_policy(f"ppo:{tmp_path / 'junk.zip'}", env)
    assert not (tmp_path / "model.zip").exists()


def _parser():
    return build_parser()  # the real `vform` parser, every subcommand wired


def test_train_command_parses_and_trains(tmp_path, capsys):
    parser = _parser()
    args = parser.parse_args(
        ["train", "--algo", "ppo", "--suite", "smoke", "--timesteps", "1.6e2", "--out",
         str(tmp_path), "--envs", "1", "--max-steps", "20", "--set", "collision=20",
         "--set", "noise=false", "--hp", "n_steps=32", "--hp", "batch_size=80", "--quiet"]
    )  # fmt: skip
    assert args.handler is train_cmd.run and args.timesteps == 160 and args.seed == 0
    assert args.overrides == [("collision", 20), ("noise", False)]
    assert train_cmd.run(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["num_timesteps"] == 160
    summary = json.loads((tmp_path / "train.json").read_text())
    assert summary["env_overrides"] == {"collision": 20, "noise": False}
    assert summary["suite"] == "smoke" and summary["command"].startswith("vform ")
    assert (
        parser.parse_args(
            [
                "train",
                "--algo",
                "sac",
                "--scenario",
                "open",
                "--timesteps",
                "10",
                "--out",
                "x",
                "--max-steps",
                "none",
            ]
        ).max_steps
        is None
    )


@pytest.mark.parametrize(
    "argv",
    # (No --scenario, --suite or --map: refused by the command, before any work, as --map
    # needs its own checks: tests/test_cli_maps.py.)
    [
        ["--algo", "ppo", "--scenario", "open", "--suite", "smoke", "--timesteps", "1"],
        ["--algo", "a2c", "--scenario", "open", "--timesteps", "10", "--out", "x"],
        ["--algo", "ppo", "--scenario", "open", "--timesteps", "1.5", "--out", "x"],
        ["--algo", "ppo", "--scenario", "open", "--timesteps", "10", "--out", "x", "--set", "k"],
    ],
)
def test_train_command_rejects_bad_arguments(argv):
    with pytest.raises(SystemExit) as exit_:
        _parser().parse_args(["train", *argv])
    assert exit_.value.code == 2
