"""The DMPC as teacher (``vform train --algo bc | dagger``, :mod:`baselines.imitation`):
behaviour cloning lowers its imitation loss and saves a PPO model that the evaluation's
loaders drive; DAgger aggregates states its learner drove into, each labelled with exactly
what the DMPC commands there; ``vform train --algo ppo --init`` starts from those weights;
bad flags are one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from stable_baselines3 import PPO

import vform_env
from baselines import train as train_module
from baselines.imitation import Student, train_imitation
from baselines.imitation_data import Collector
from baselines.provenance import EnvMismatchError, load_trained
from baselines.sb3 import SB3Policy
from baselines.train import train
from baselines.train_output import read_summary
from baselines.train_stats import TrainingStats
from baselines.training_envs import EnvFactory, resolve_tasks
from controllers.policy import DMPCPolicy
from vform_cli.main import main
from vform_env import scenarios

STEPS = 60  # episode cap of these tests [control steps]
TINY_PPO = {"n_steps": 32, "batch_size": 80, "n_epochs": 1}


def _env(**overrides):
    return vform_env.parallel_env(scenarios.get_scenario("open", 0), max_steps=STEPS, **overrides)


@pytest.fixture(scope="module")
def bc(tmp_path_factory):
    out = tmp_path_factory.mktemp("bc") / "run"
    result = train_imitation(
        "bc", "open", 1500, 0, out, max_steps=STEPS, hyperparameters={"epochs": 6}, progress=False
    )
    return out, result


def test_behaviour_cloning_lowers_its_loss_and_saves_a_drivable_ppo_model(bc):
    out, result = bc
    (record,) = result.summary["imitation"]["rounds"]
    losses = record["epoch_losses"]
    assert len(losses) == 6 and losses[-1] < losses[0]
    assert record["beta"] == 1.0 and record["learner_share"] == 0.0
    summary, why = read_summary(out / "train.json")
    assert summary is not None, why  # a train.json of vform's: --overwrite may replace it
    assert summary["algo"] == "bc" and summary["max_steps"] == STEPS
    assert summary["num_timesteps"] >= 1500 and summary["env_options"]["num_robots"] == 5
    assert isinstance(PPO.load(out / "model.zip", device="cpu"), PPO)
    env = _env()
    observations, _ = env.reset(seed=3)
    for policy in (SB3Policy.load("bc", out, env), load_trained("bc", out, [env])):
        actions = policy.act(observations, {})
        box = env.action_space(env.possible_agents[0])
        assert set(actions) == set(env.possible_agents)
        for action in actions.values():
            assert action.shape == box.shape and box.contains(action)


def test_dagger_aggregates_the_states_its_learner_drives_into(tmp_path):
    result = train_imitation(
        "dagger",
        "open",
        900,
        0,
        tmp_path / "run",
        max_steps=STEPS,
        hyperparameters={"rounds": 3, "epochs": 2},
        progress=False,
    )
    rounds = result.summary["imitation"]["rounds"]
    sizes = [record["dataset"] for record in rounds]
    assert len(rounds) == 3 and sizes == sorted(set(sizes))  # grows every round
    assert [record["beta"] for record in rounds] == [1.0, 0.0, 0.0]
    assert rounds[0]["learner_share"] == 0.0
    assert all(record["learner_share"] == 1.0 for record in rounds[1:])
    assert result.summary["num_timesteps"] == sizes[-1]


def test_every_label_is_what_the_dmpc_commands_where_the_learner_drove():
    _, _, tasks = resolve_tasks("open", 0)
    teacher_run = Collector(tasks, max_steps=STEPS, seed=5).collect(200)
    collector = Collector(tasks, max_steps=STEPS, seed=5)
    student = Student(
        collector.observation_space,
        collector.action_space,
        {"policy_kwargs": {"net_arch": [16]}, "learning_rate": 1e-3, "batch_size": 8},
        seed=1,
    )
    batch = collector.collect(200, student.act, beta=0.0)
    assert batch.driven.all() and not teacher_run.driven.any()
    np.testing.assert_array_equal(batch.actions, student.act(batch.observations))
    # The same reset, then the learner's commands: the states part from the DMPC's run.
    n = 5
    np.testing.assert_array_equal(batch.observations[:n], teacher_run.observations[:n])
    assert not np.allclose(batch.observations[-n:], teacher_run.observations[-n:])
    # Replayed with a fresh DMPC, which is called at every state whoever drives.
    env = EnvFactory(tasks, {}, STEPS)()
    dmpc = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=5)
    dmpc.reset()
    for step in range(len(batch) // n):
        rows = slice(step * n, (step + 1) * n)
        commands = dmpc.act(observations, infos)
        agents = env.possible_agents
        np.testing.assert_array_equal(np.stack([commands[a] for a in agents]), batch.labels[rows])
        np.testing.assert_array_equal(
            np.stack([observations[a] for a in agents]), batch.observations[rows]
        )
        applied = dict(zip(agents, batch.actions[rows], strict=True))
        observations, _, _, _, infos = env.step(applied)


def test_a_mixture_applies_each_drivers_commands_in_proportion():
    _, _, tasks = resolve_tasks("open", 0)
    collector = Collector(tasks, max_steps=STEPS, seed=0)
    batch = collector.collect(300, lambda m: np.zeros((len(m), 3), np.float32), beta=0.5)
    assert 0.3 < batch.driven.mean() < 0.7
    np.testing.assert_array_equal(batch.actions[batch.driven], 0.0)
    np.testing.assert_array_equal(batch.actions[~batch.driven], batch.labels[~batch.driven])
    with pytest.raises(ValueError, match="learner"):
        collector.collect(10, None, beta=0.5)


def test_ppo_init_starts_from_the_imitated_policy(bc, tmp_path, monkeypatch):
    out, _ = bc
    # As built: no learning, and nothing seen in the training envs.
    monkeypatch.setattr(train_module, "_learn", lambda *args, **kwargs: TrainingStats(5))
    result = train(
        "ppo", "open", 160, 0, tmp_path / "ppo", n_envs=1, max_steps=STEPS,
        hyperparameters=TINY_PPO, progress=False, init=out, processes=False,
    )  # fmt: skip
    assert result.summary["init"] == str(out / "model.zip")
    env = _env()
    observations, _ = env.reset(seed=7)
    matrix = np.stack(list(observations.values()))
    matrix = np.concatenate([matrix, matrix + np.random.default_rng(0).normal(size=matrix.shape)])
    teacher = PPO.load(out / "model.zip", device="cpu")
    started = PPO.load(tmp_path / "ppo" / "model.zip", device="cpu")
    ours, _ = started.predict(matrix.astype(np.float32), deterministic=True)
    theirs, _ = teacher.predict(matrix.astype(np.float32), deterministic=True)
    np.testing.assert_array_equal(ours, theirs)


def test_ppo_init_refuses_other_nets_or_env_options(bc, tmp_path):
    out, _ = bc
    common = {"n_envs": 1, "max_steps": STEPS, "progress": False, "init": out}
    with pytest.raises(ValueError, match="policy_kwargs"):
        train("ppo", "open", 160, 0, tmp_path / "a", **common,
              hyperparameters=TINY_PPO | {"policy_kwargs": {"net_arch": [8]}})  # fmt: skip
    with pytest.raises(EnvMismatchError, match="obs_obstacles"):
        train("ppo", "open", 160, 0, tmp_path / "b", **common, overrides={"obs_obstacles": 4},
              hyperparameters=TINY_PPO)  # fmt: skip
    with pytest.raises(ValueError, match="algo ppo"):
        train("sac", "open", 160, 0, tmp_path / "c", **common)
    assert not any((tmp_path / name).exists() for name in "abc")


def test_the_command_line_trains_bc_then_ppo_from_it(tmp_path, capsys):
    out = tmp_path / "bc"
    argv = ["train", "--algo", "bc", "--scenario", "open", "--timesteps", "400", "--max-steps",
            str(STEPS), "--hp", "epochs=2", "--out", str(out), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["model"] == str(out / "model.zip") and len(printed["rounds"]) == 1
    ppo = tmp_path / "ppo"
    argv = ["train", "--algo", "ppo", "--scenario", "open", "--timesteps", "160", "--envs",
            "1", "--vec", "inproc", "--max-steps", str(STEPS), "--init", str(out), "--out",
            str(ppo), "--quiet", "--hp", "n_steps=32", "--hp", "batch_size=80"]  # fmt: skip
    assert main(argv) == 0
    assert json.loads((ppo / "train.json").read_text())["init"] == str(out / "model.zip")


BASE = ["train", "--scenario", "open", "--timesteps", "400", "--quiet"]


def test_noise_perturbs_the_dmpcs_applied_commands_but_never_its_labels():
    _, _, tasks = resolve_tasks("open", 0)
    clean = Collector(tasks, max_steps=STEPS, seed=0).collect(300)
    collector = Collector(tasks, max_steps=STEPS, seed=0)
    noisy = collector.collect(300, noise=0.2, rng=np.random.default_rng(0))
    box = collector.action_space
    assert not noisy.driven.any()
    assert np.all(noisy.actions >= box.low) and np.all(noisy.actions <= box.high)
    # Each applied command is its label jittered by about 0.2 of the half-width.
    spread = np.std((noisy.actions - noisy.labels) / ((box.high - box.low) / 2), axis=0)
    assert np.all((spread > 0.1) & (spread < 0.3)), spread
    # The same reset, then other commands: the states part from the DMPC's own run, and
    # every label is still the DMPC's command (replayed from the same states below).
    np.testing.assert_array_equal(noisy.observations[:5], clean.observations[:5])
    assert not np.allclose(noisy.observations[-5:], clean.observations[-5:])
    env = EnvFactory(tasks, {}, STEPS)()
    dmpc = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    dmpc.reset()
    for step in range(10):
        rows = slice(step * 5, (step + 1) * 5)
        commands = dmpc.act(observations, infos)
        agents = env.possible_agents
        np.testing.assert_array_equal(np.stack([commands[a] for a in agents]), noisy.labels[rows])
        applied = dict(zip(agents, noisy.actions[rows], strict=True))
        observations, _, _, _, infos = env.step(applied)
    with pytest.raises(ValueError, match="noise"):
        collector.collect(10, noise=1.5)


BAD = {
    "envs": (["--algo", "bc", "--envs", "2"], "--envs"),
    "resume": (["--algo", "dagger", "--resume", "x.zip"], "--resume"),
    "checkpoints": (["--algo", "bc", "--checkpoint-every", "100"], "--checkpoint-every"),
    "vec": (["--algo", "bc", "--vec", "inproc"], "--vec"),
    "init-bc": (["--algo", "bc", "--init", "x.zip"], "--init"),
    "rllib": (["--algo", "bc", "--backend", "rllib"], "rllib"),
    "rounds-bc": (["--algo", "bc", "--hp", "rounds=2"], "rounds=2"),
    "rounds-0": (["--algo", "dagger", "--hp", "rounds=0"], "rounds=0"),
    "beta": (["--algo", "dagger", "--hp", "beta_decay=1.5"], "beta_decay=1.5"),
    "epochs": (["--algo", "bc", "--hp", "epochs=0"], "epochs=0"),
    "noise": (["--algo", "bc", "--hp", "noise=2"], "noise=2"),
    "ppo-key": (["--algo", "bc", "--hp", "n_steps=8"], "n_steps=8"),
    "budget": (["--algo", "dagger", "--hp", "rounds=500"], "rounds=500"),
    "init-missing": (["--algo", "ppo", "--init", "nowhere"], "nowhere"),
    "init-resume": (["--algo", "ppo", "--init", "a.zip", "--resume", "b.zip"], "--resume"),
}


@pytest.mark.parametrize(("flags", "named"), BAD.values(), ids=BAD.keys())
def test_bad_flags_are_one_line_errors_before_anything_is_written(tmp_path, capsys, flags, named):
    out = tmp_path / "run"
    assert main([*BASE, *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and named in err, err
    assert not out.exists()
