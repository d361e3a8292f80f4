"""RLlib's new API stack as the training backend: one-iteration runs in local mode, the run
folder they leave, the checkpoint as an ``rllib:PATH`` policy, the checks before Ray starts,
and what in an output folder a training may replace (with a stand-in Algorithm: no Ray)."""

from __future__ import annotations

import errno
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import ray
import torch
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.core.columns import Columns
from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_MODULE_STEPS_SAMPLED_LIFETIME
from support import file_tree as _tree

import vform_env
from baselines import rllib as rllib_module
from baselines.provenance import EnvMismatchError, ProvenanceWarning, env_options
from baselines.rllib import CHECKPOINT, train_rllib
from baselines.rllib_hyperparameters import check_hyperparameters
from baselines.rllib_policy import RLlibPolicy
from vform_cli.main import main
from vform_eval.policies import PolicySpec, make_policy

ROOT = Path(__file__).resolve().parents[2]
# One small iteration: 100 agent transitions (20 env steps of 5 robots) per batch.
TINY = {
    "ppo": {"train_batch_size_per_learner": 100, "minibatch_size": 50, "num_epochs": 1},
    "appo": {"train_batch_size_per_learner": 100},
    "sac": {
        "train_batch_size_per_learner": 32,
        "num_steps_sampled_before_learning_starts": 50,
        "replay_buffer_config": {"type": "MultiAgentEpisodeReplayBuffer", "capacity": 1000},
    },
}
# train.json's keys on the SB3 path (baselines.train._summary).
SB3_KEYS = {
    "algo",
    "source",
    "scenario",
    "suite",
    "tasks",
    "timesteps",
    "num_timesteps",
    "resumed_from",
    "resumed_at_timesteps",
    "seed",
    "n_envs",
    "num_agents",
    "max_steps",
    "env_overrides",
    "env_options",
    "hyperparameters",
    "torch_threads",
    "wall_time_s",
    "versions",
    "command",
}


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    """Two PPO iterations in local mode (no env runner), a checkpoint after the first."""
    out = tmp_path_factory.mktemp("rllib") / "ppo"
    result = train_rllib(
        "ppo",
        "open",
        200,
        seed=3,
        out_dir=out,
        max_steps=20,
        hyperparameters=TINY["ppo"],
        checkpoint_every=100,
        progress=False,
        command="vform train --backend rllib ...",
    )
    return out, result


def _observations():
    env = vform_env.parallel_env("open", max_steps=20)
    observations, infos = env.reset(seed=0)
    for _ in range(3):
        observations, _, _, _, infos = env.step({a: np.full(3, 0.3) for a in env.agents})
    return env, observations, infos


def test_ppo_writes_the_sb3_run_folder_contract(ppo_run):
    out, result = ppo_run
    summary = json.loads((out / "train.json").read_text())
    assert summary == result.summary
    assert summary.keys() >= SB3_KEYS
    assert summary["algo"] == "ppo" and summary["backend"] == "rllib"
    assert summary["scenario"] == "open" and summary["seed"] == 3
    assert summary["num_agents"] == 5 and summary["max_steps"] == 20
    assert summary["env_runners"] == 0 and summary["address"] is None
    # Whole iterations of 100 agent transitions: exactly two reach 200.
    assert summary["num_timesteps"] == 200 and summary["iterations"] == 2
    assert summary["hyperparameters"]["minibatch_size"] == 50
    assert summary["versions"]["ray"] == ray.__version__
    assert summary["tasks"][0]["content_hash"]
    # The provenance the evaluation checks: the training env's resolved options.
    assert summary["env_options"] == env_options(vform_env.parallel_env("open", max_steps=20))
    assert result.checkpoint == out / CHECKPOINT
    assert (out / CHECKPOINT / "rllib_checkpoint.json").is_file()
    assert (out / "checkpoints" / "ppo_100_steps" / "rllib_checkpoint.json").is_file()
    assert any((out / "tb").rglob("events.out.tfevents.*"))
    # Ray was started for the run and stopped after it.
    assert not ray.is_initialized()


def test_the_checkpoint_acts_as_rllib_path_with_the_gaussian_mean(ppo_run):
    out, _ = ppo_run
    env, observations, infos = _observations()
    policy = make_policy(f"rllib:{out}", env)
    assert isinstance(policy, RLlibPolicy)
    policy.reset()
    actions = policy.act(observations, infos)
    assert list(actions) == env.possible_agents
    # Deterministic: the mean of the module's Gaussian, mapped from [-1, 1] to the bounds
    # as RLlib's env runners did in training (normalize_actions).
    matrix = torch.from_numpy(np.stack([observations[a] for a in env.possible_agents]))
    with torch.no_grad():
        inputs = policy.model.forward_inference({Columns.OBS: matrix})
    mean = inputs[Columns.ACTION_DIST_INPUTS][:, :3].numpy()
    space = env.action_space(env.possible_agents[0])
    expected = space.low + (np.clip(mean, -1, 1) + 1) * (space.high - space.low) / 2
    np.testing.assert_allclose(np.stack(list(actions.values())), expected, rtol=1e-6, atol=1e-6)
    for action in actions.values():
        assert action.dtype == np.float32 and space.contains(action)
    # The run folder, its final checkpoint, a periodic one and the bare module all load.
    module = out / CHECKPOINT / "learner_group" / "learner" / "rl_module" / "shared"
    final = make_policy(f"rllib:{out / CHECKPOINT}", env)
    # A bare module has no train.json to vouch for its layout: RLlib's pickles only on trust.
    with pytest.raises(ValueError, match="--trust-pickle"):
        make_policy(f"rllib:{module}", env)
    with pytest.warns(ProvenanceWarning, match="no train.json beside the model"):
        bare = make_policy(f"rllib:{module}", env, trust_pickle=True)
    for again in (final.act(observations, infos), bare.act(observations, infos)):
        for agent in actions:
            np.testing.assert_array_equal(again[agent], actions[agent])
    periodic = make_policy(f"rllib:{out}/checkpoints/ppo_100_steps", env)
    assert set(periodic.act(observations, infos)) == set(actions)
    assert PolicySpec.parse(f"rllib:{out}/{CHECKPOINT}").short_name == f"rllib:{out.name}"


def test_the_checkpoint_refuses_an_env_unlike_its_training(ppo_run):
    out, _ = ppo_run
    other = vform_env.parallel_env("open", max_steps=20, v_max=0.5)
    with pytest.raises(EnvMismatchError, match=re.escape("v_max: 1.0 trained vs 0.5 now")):
        make_policy(f"rllib:{out}", other)
    with pytest.raises(FileNotFoundError, match="rllib checkpoint"):
        make_policy(f"rllib:{out}/nothing", other)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["appo", "sac"])
def test_appo_and_sac_train_one_iteration_and_act(tmp_path, algo):
    result = train_rllib(
        algo,
        "open",
        50,
        seed=0,
        out_dir=tmp_path,
        max_steps=20,
        hyperparameters=TINY[algo],
        progress=False,
    )
    assert result.summary["algo"] == algo and result.summary["num_timesteps"] >= 50
    env, observations, infos = _observations()
    actions = make_policy(f"rllib:{tmp_path}", env).act(observations, infos)
    space = env.action_space(env.possible_agents[0])
    assert list(actions) == env.possible_agents
    assert all(space.contains(a) for a in actions.values())


@pytest.mark.parametrize(
    ("hp", "message"),
    [
        ({"lr": -1}, "hyperparameter lr must be a number > 0, got -1"),
        ({"n_steps": 8}, "unknown ppo hyperparameter(s) n_steps"),
        ({"minibatch_size": 5000}, "minibatch_size 5000 exceeds train_batch_size_per_learner"),
        ({"fcnet_hiddens": [0]}, "hyperparameter fcnet_hiddens must be a list of layer widths"),
        ({"clip_actions": True}, "unknown ppo hyperparameter(s) clip_actions"),
    ],
)
def test_bad_hyperparameters_are_one_line_before_ray_starts(hp, message):
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        check_hyperparameters("ppo", hp)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--algo", "appo", "--hp", "lr=-1"], "lr must be a number > 0"),
        (["--algo", "ppo", "--resume", "x.zip"], "--resume is a --backend sb3 option"),
        (["--algo", "ppo", "--vec", "inproc"], "--vec is a --backend sb3 option"),
        (["--algo", "ppo", "--env-runners", "-1"], "--env-runners must be >= 0"),
        (["--algo", "sac", "--set", "nope=1"], "nope"),
        (["--algo", "ppo", "--scenario", "nowhere"], "unknown scenario or suite 'nowhere'"),
    ],
)
def test_cli_refuses_bad_arguments_in_one_line_before_ray_starts(tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    argv = ["train", "--backend", "rllib", "--timesteps", "100", "--out", str(out)]
    if "--scenario" not in extra:
        argv += ["--scenario", "open"]
    assert main([*argv, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not out.exists() and not ray.is_initialized()


def test_cli_refuses_the_other_backends_options(tmp_path, capsys):
    base = ["train", "--scenario", "open", "--timesteps", "100", "--out", str(tmp_path / "r")]
    assert main([*base, "--algo", "appo"]) == 2
    assert "--algo appo needs --backend rllib" in capsys.readouterr().err
    assert main([*base, "--algo", "ppo", "--env-runners", "2"]) == 2
    assert "--env-runners is a --backend rllib option" in capsys.readouterr().err
    assert main([*base, "--algo", "ppo", "--address", "auto"]) == 2
    assert "--address is a --backend rllib option" in capsys.readouterr().err


def test_cli_trains_and_an_existing_checkpoint_needs_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--backend", "rllib", "--algo", "ppo", "--scenario", "open"]
    argv += ["--timesteps", "100", "--max-steps", "20", "--out", str(out), "--quiet"]
    argv += [f"--hp={k}={v}" for k, v in TINY["ppo"].items()]
    assert main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["checkpoint"] == str(out / CHECKPOINT) and printed["num_timesteps"] == 100
    assert json.loads((out / "train.json").read_text())["command"].startswith("vform")
    assert main(argv) == 2
    assert "already exists (pass --overwrite)" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0


def test_vform_run_with_the_dmpc_never_imports_ray(tmp_path):
    code = (
        "import sys\n"
        "from vform_cli.main import main\n"
        f"argv = ['run', '--scenario', 'open', '--max-steps', '2', '--quiet', '--out', "
        f"{str(tmp_path / 'run')!r}]\n"
        "assert main(argv) == 0\n"
        f"argv = ['compare', '--suite', 'smoke', '--policy', 'dmpc,pf', '--max-steps', '2', "
        f"'--no-plots', '--quiet', '--out', {str(tmp_path / 'cmp')!r}]\n"
        "assert main(argv) == 0\n"
        "assert 'ray' not in sys.modules\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr[-2000:]


# --- What in the output folder an RLlib training may replace ------------------------------


def _finished_training(folder: Path) -> Path:
    """A folder as a finished `vform train --backend rllib` leaves it, beside its owner's
    files (the summary has every key vform writes; the checkpoints are stand-ins)."""
    summary = dict.fromkeys(SB3_KEYS) | {"algo": "ppo", "backend": "rllib", "env_overrides": {}}
    (folder / "checkpoint" / "learner_group").mkdir(parents=True)
    (folder / "checkpoint" / "rllib_checkpoint.json").write_text('{"old": true}')
    (folder / "checkpoint" / "learner_group" / "state.pkl").write_bytes(b"old weights")
    (folder / "checkpoints" / "ppo_100_steps").mkdir(parents=True)
    (folder / "checkpoints" / "ppo_100_steps" / "rllib_checkpoint.json").write_text("{}")
    (folder / "tb" / "ppo").mkdir(parents=True)
    (folder / "tb" / "ppo" / "events.out.tfevents.1.host.1.0").write_bytes(b"old scalars")
    (folder / "train.json").write_text(json.dumps(summary))
    (folder / "notes.txt").write_text("my notes\n")
    return folder


class _FakeAlgorithm:
    """Stands in for RLlib's Algorithm: 100 agent transitions per iteration, a checkpoint
    that is one file; ``fail`` raises in ``train`` or while saving the final checkpoint."""

    logdir = None

    def __init__(self, fail: str | None = None):
        self.fail, self.steps, self.saved = fail, 0, []

    def train(self):
        if self.fail == "ctrl-c while training":
            raise KeyboardInterrupt
        self.steps += 100
        return {ENV_RUNNER_RESULTS: {NUM_MODULE_STEPS_SAMPLED_LIFETIME: {"shared": self.steps}}}

    def save_to_path(self, path):
        Path(path).mkdir(parents=True, exist_ok=True)
        (Path(path) / "rllib_checkpoint.json").write_text('{"new": true}')
        self.saved.append(Path(path))
        if self.fail == "disk full while saving":
            raise OSError(errno.ENOSPC, "No space left on device")
        return path

    def stop(self):
        pass


@pytest.fixture()
def fake_algorithm(monkeypatch):
    """Trains with :class:`_FakeAlgorithm` instead of starting Ray."""
    made = []

    def build(self, *args, **kwargs):
        made.append(_FakeAlgorithm(made_fail[0]))
        return made[-1]

    made_fail = [None]
    monkeypatch.setattr(rllib_module, "_start_ray", lambda *args: False)
    monkeypatch.setattr(AlgorithmConfig, "build_algo", build)
    return made_fail, made


@pytest.fixture()
def no_ray(monkeypatch):
    def started(*args, **kwargs):
        raise AssertionError("Ray started before the output folder was checked")

    monkeypatch.setattr(rllib_module, "_start_ray", started)


def _rllib(out, **kwargs):
    options = {"max_steps": 20, "hyperparameters": TINY["ppo"], "progress": False}
    return train_rllib("ppo", "open", 200, seed=0, out_dir=out, **(options | kwargs))


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_train_json_or_checkpoint_vform_did_not_write_is_refused(tmp_path, no_ray, overwrite):
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "train.json").write_text('{"my": "config"}')
    (proj / "notes.txt").write_text("mine\n")
    # A train.json of someone else's, alone or beside a checkpoint; a checkpoint alone.
    for step, message in [
        (lambda: None, r"train\.json was not written by vform train"),
        (lambda: (proj / "checkpoint").mkdir(), r"train\.json was not written by vform train"),
        (lambda: (proj / "train.json").unlink(), "vform train did not write it"),
    ]:
        step()
        before = _tree(tmp_path)
        with pytest.raises(ValueError, match=message):
            _rllib(proj, overwrite=overwrite)
        assert _tree(tmp_path) == before
    assert not ray.is_initialized()


def test_a_symlinked_checkpoint_is_refused(tmp_path, no_ray):
    proj = _finished_training(tmp_path / "proj")
    (proj / "checkpoint").rename(tmp_path / "elsewhere")
    (proj / "checkpoint").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    before = _tree(tmp_path)
    with pytest.raises(ValueError, match="its checkpoint is a symbolic link"):
        _rllib(proj, overwrite=True)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("fail", ["ctrl-c while training", "disk full while saving"])
def test_an_interrupted_overwrite_keeps_the_earlier_checkpoint(tmp_path, fake_algorithm, fail):
    fake_algorithm[0][0] = fail
    proj = _finished_training(tmp_path / "proj")
    before = _tree(tmp_path)
    with pytest.raises(KeyboardInterrupt if fail.startswith("ctrl-c") else OSError):
        _rllib(proj, overwrite=True)
    assert _tree(tmp_path) == before  # the previous model, whole; nothing of the new run


def test_overwrite_replaces_the_whole_training_at_the_end(tmp_path, fake_algorithm):
    proj = _finished_training(tmp_path / "proj")
    old = _tree(proj)
    result = _rllib(proj, overwrite=True, checkpoint_every=10**6)
    new = _tree(proj)
    (algorithm,) = fake_algorithm[1]
    # Saved under a hidden name first, renamed to checkpoint/ when complete.
    assert [p.name.startswith(".checkpoint.partial-") for p in algorithm.saved] == [True]
    assert json.loads((proj / CHECKPOINT / "rllib_checkpoint.json").read_text()) == {"new": True}
    assert not (proj / CHECKPOINT / "learner_group").exists()
    assert not (proj / "checkpoints").exists()  # none of the earlier run's left to resume
    assert [k for k in new if "tfevents" in k] != [k for k in old if "tfevents" in k]
    assert json.loads((proj / "train.json").read_text()) == json.loads(json.dumps(result.summary))
    assert new["notes.txt"] == old["notes.txt"]
    assert sorted(p.name for p in proj.iterdir() if p.name.startswith(".")) == []
    # Without --overwrite, the training now there is kept.
    before = _tree(tmp_path)
    with pytest.raises(FileExistsError, match=re.escape("already exists (pass --overwrite)")):
        _rllib(proj)
    assert _tree(tmp_path) == before


def test_cli_trains_on_a_map(tmp_path, capsys):
    """--map with --backend rllib: the planned scenario travels to the env runners as built."""
    occupied = np.zeros((30, 60), dtype=bool)
    occupied[12:18, 28:32] = True
    np.save(tmp_path / "hall.npy", occupied)
    out = tmp_path / "run"
    argv = ["train", "--backend", "rllib", "--algo", "ppo", "--map", str(tmp_path / "hall.npy")]
    argv += ["--start", "5,15", "--goal", "55,15", "--timesteps", "100", "--max-steps", "20"]
    argv += ["--out", str(out), "--quiet", *(f"--hp={k}={v}" for k, v in TINY["ppo"].items())]
    assert main(argv) == 0
    capsys.readouterr()
    summary = json.loads((out / "train.json").read_text())
    assert summary["source"] == "map" and summary["scenario"] == "hall"
    assert summary["tasks"][0]["map"]["start"] == [5.0, 15.0]
