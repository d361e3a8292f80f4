"""MAPPO (TorchRL's parts, a centralised critic on state()): one command trains it, its
model drives any env like a saved PPO model, and loading it runs no code."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch
from support import Payload

import vform_env
from baselines.hyperparameters import default_hyperparameters
from baselines.mappo import MAPPOPolicy, _actor, collect, load_mappo, mappo_learn, scaled_state
from baselines.train import train
from baselines.training_envs import training_vector_env
from vform_cli.main import main
from vform_eval.compare import compare
from vform_eval.policies import make_policy

TINY = {"n_steps": 16, "batch_size": 160, "n_epochs": 2}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("mappo")
    train("mappo", "suite:smoke", 5_000, 0, out, n_envs=4, max_steps=30,
          hyperparameters=TINY, checkpoint_every=2_000, progress=False)  # fmt: skip
    return out


def test_train_writes_a_model_a_summary_checkpoints_and_logs(trained):
    summary = json.loads((trained / "train.json").read_text())
    assert summary["algo"] == "mappo" and summary["backend"] == "torchrl"
    assert summary["num_timesteps"] >= 5_000 and summary["actions"] == "normalised"
    assert summary["training_envs"]["transitions"] == summary["num_timesteps"]
    assert summary["hyperparameters"]["n_steps"] == 16
    # Rollouts of 4 envs x 5 robots x 16 steps; a checkpoint at each 2,000 crossed.
    done = range(320, summary["num_timesteps"] + 1, 320)
    crossed = [t for t in done if t // 2_000 > (t - 320) // 2_000]
    assert crossed == [2240, 4160]
    assert sorted(p.name for p in (trained / "checkpoints").iterdir()) == [
        f"mappo_{t}_steps.zip" for t in crossed
    ]
    assert any((trained / "tb" / "mappo_1").glob("events.out.tfevents.*"))
    with zipfile.ZipFile(trained / "model.zip") as archive:
        assert sorted(archive.namelist()) == ["actor.npz", "spec.json"]


def test_the_model_drives_an_env_like_any_policy(trained):
    env = vform_env.parallel_env("open", max_steps=20)
    policy = make_policy(f"mappo:{trained}", env)
    assert isinstance(policy, MAPPOPolicy)
    observations, infos = env.reset(seed=0)
    actions = policy.act(observations, infos)
    assert list(actions) == env.possible_agents
    high = env.action_space("robot_0").high
    for action in actions.values():
        assert action.shape == (3,) and np.all(np.abs(action) <= high + 1e-6)
    # The same observations, the same actions: deterministic.
    again = policy.for_env(env).act(observations, infos)
    assert all(np.array_equal(actions[a], again[a]) for a in actions)
    result = compare("smoke", [f"mappo:{trained}/model.zip", "pf"], max_steps=10, plots=False)
    assert len(result["rows"]) == 8


def test_a_model_holding_a_pickle_is_refused_without_running_it(trained, tmp_path):
    marker = tmp_path / "ran"
    crafted = tmp_path / "model.zip"
    with zipfile.ZipFile(trained / "model.zip") as archive:
        spec = archive.read("spec.json")
    # An object array: numpy can only store it as a pickle, which would run the payload.
    payload = np.array([Payload(marker)], dtype=object)
    with zipfile.ZipFile(crafted, "w") as archive:
        archive.writestr("spec.json", spec)
        with archive.open("actor.npz", "w") as handle:
            np.savez(handle, weights=payload)
    env = vform_env.parallel_env("open")
    with pytest.raises(ValueError, match="not a MAPPO model"):
        load_mappo("mappo", crafted, [env])
    assert not marker.exists()


def test_the_critics_state_is_in_the_unit_box():
    env = vform_env.parallel_env("paper")
    env.reset(seed=0)
    state = scaled_state(env.state()[None], [env.arena])
    assert state.shape == (1, 30) and np.all(np.abs(state) <= 1)


def test_cli_trains_mappo_and_refuses_what_it_lacks(tmp_path, capsys):
    out = tmp_path / "m"
    args = ["train", "--algo", "mappo", "--scenario", "open", "--timesteps", "640",
            "--envs", "2", "--max-steps", "20", "--quiet", "--hp", "n_steps=16",
            "--hp", "batch_size=80"]  # fmt: skip
    assert main([*args, "--out", str(out)]) == 0
    assert (out / "model.zip").is_file()
    assert main([*args, "--out", str(tmp_path / "r"), "--resume", str(out / "model.zip")]) == 2
    assert "--resume is for ppo/sac training" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "h"), "--hp", "net_arch=[]"]) == 2
    assert "net_arch" in capsys.readouterr().err


def test_a_minibatch_remainder_of_one_env_step_trains_to_finite_weights(tmp_path):
    # 4 envs x 16 steps = 64 env-steps in minibatches of 45 // 5 = 9: 64 = 7 x 9 + 1. A
    # minibatch of one env-step would normalise advantages by the std of one value (NaN).
    hp = {"n_steps": 16, "batch_size": 45, "n_epochs": 1}
    result = train("mappo", "open", 320, 0, tmp_path, n_envs=4, max_steps=30,
                   hyperparameters=hp, progress=False)  # fmt: skip
    for parameter in result.model.parameters():
        assert np.isfinite(parameter.detach().numpy()).all()


def test_rollouts_sample_actions_and_one_update_moves_the_actors_network():
    # TorchRL's actors act deterministically unless told: a rollout of the Gaussian's means
    # gives every sample d log pi / d loc = 0, so PPO moved only the state-independent scale.
    torch.manual_seed(0)
    vector = training_vector_env(tuple(vform_env.suites.suite("smoke"))[:1], 2, {}, 20)
    params = default_hyperparameters("mappo") | {"n_steps": 8, "batch_size": 40, "n_epochs": 1}
    n, size = vector.num_robots, vector.single_observation_space.shape[-1]
    net, actor = _actor(size, n, params)
    observation, infos = vector.reset(seed=0)
    rollout, *_ = collect(vector, actor, 8, observation, infos, np.ones(2, dtype=bool))
    data = rollout.data
    with torch.no_grad():
        loc, scale = net(data["agents", "observation"])
    action = data["agents", "action"]
    assert (action - loc).abs().mean() > 0.1 * scale.mean()  # samples, not the mean
    normal = torch.distributions.Independent(torch.distributions.Normal(loc, scale), 1)
    assert torch.allclose(normal.log_prob(action), data["agents", "action_log_prob"], atol=1e-4)

    torch.manual_seed(0)
    first = _actor(size, n, params)[0][0]
    trained_net, _ = mappo_learn(vector, params, 2 * n * 8, 0, progress=False)
    vector.close()
    moved = [
        float((after - before).detach().abs().max())
        for before, after in zip(first.parameters(), trained_net[0].parameters(), strict=True)
    ]
    assert min(moved) > 1e-4, moved  # every layer of the MLP, not only the scale
