"""``vform train`` input checks: bad hyperparameters, output folders, --resume with --hp,
and torch's thread count — every refusal happens before training and leaves no folder."""

from __future__ import annotations

import json

import pytest
import torch

from baselines.hyperparameters import check_hyperparameters
from baselines.sb3 import ALGORITHMS
from baselines.train import train
from vform_cli.main import build_parser, main
from vform_eval.policies import TRAINED_KINDS

# The smallest sizes of tests/baselines/test_sb3_training.py: one rollout of 32 steps x 5
# robots per 160 transitions.
TINY_PPO = {"n_steps": 32, "batch_size": 80, "n_epochs": 2}


def _tiny(out, timesteps=160, **kwargs):
    options = {"n_envs": 1, "max_steps": 40, "progress": False, "checkpoint_every": 160}
    return train("ppo", "open", timesteps, seed=0, out_dir=out, **(options | kwargs))


def _one_line_error(argv, capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


BAD_HYPERPARAMETERS = {
    # family: [(algo, hyperparameters, the key the message must name, its value as shown)]
    "zero or negative size": [
        ("ppo", {"n_steps": 0}, "n_steps", "0"),
        ("ppo", {"n_steps": -32}, "n_steps", "-32"),
        ("ppo", {"batch_size": 1}, "batch_size", "1"),
        ("ppo", {"n_epochs": 0}, "n_epochs", "0"),
        ("sac", {"buffer_size": 0}, "buffer_size", "0"),
        ("sac", {"batch_size": -1}, "batch_size", "-1"),
        ("sac", {"learning_starts": -1}, "learning_starts", "-1"),
        ("sac", {"gradient_steps": 0}, "gradient_steps", "0"),
        ("sac", {"train_freq": (0, "step")}, "train_freq", "(0, 'step')"),
        ("ppo", {"policy_kwargs": {"net_arch": [64, 0]}}, "policy_kwargs", "[64, 0]"),
    ],
    "learning rate": [
        ("ppo", {"learning_rate": 0}, "learning_rate", "0"),
        ("ppo", {"learning_rate": -1e-3}, "learning_rate", "-0.001"),
        ("sac", {"learning_rate": float("inf")}, "learning_rate", "inf"),
        ("sac", {"learning_rate": "fast"}, "learning_rate", "'fast'"),
    ],
    "gamma outside (0, 1]": [
        ("ppo", {"gamma": 0}, "gamma", "0"),
        ("ppo", {"gamma": 1.5}, "gamma", "1.5"),
        ("sac", {"gamma": -0.1}, "gamma", "-0.1"),
        ("ppo", {"gae_lambda": 1.01}, "gae_lambda", "1.01"),
        ("sac", {"tau": 0}, "tau", "0"),
    ],
    "unknown key for the algorithm": [
        ("ppo", {"warp": 9}, "warp", "9"),
        ("ppo", {"tau": 0.01}, "tau", "0.01"),
        ("sac", {"n_epochs": 4}, "n_epochs", "4"),
        ("ppo", {"seed": 3}, "seed", "3"),
        ("sac", {"device": "cuda"}, "device", "'cuda'"),
    ],
    "string, bool or fraction where a number belongs": [
        ("ppo", {"n_steps": "abc"}, "n_steps", "'abc'"),
        ("ppo", {"n_steps": True}, "n_steps", "True"),
        ("ppo", {"n_steps": 32.5}, "n_steps", "32.5"),
        ("ppo", {"clip_range": "wide"}, "clip_range", "'wide'"),
        ("sac", {"ent_coef": "auto_x"}, "ent_coef", "'auto_x'"),
        ("sac", {"ent_coef": -0.1}, "ent_coef", "-0.1"),
        ("ppo", {"policy_kwargs": "big"}, "policy_kwargs", "'big'"),
        ("sac", {"use_sde": "yes"}, "use_sde", "'yes'"),
    ],
    # 8 steps x 5 robots of one sub-env make a rollout of 40 transitions.
    "PPO minibatch larger than a rollout": [
        ("ppo", {"n_steps": 8, "batch_size": 100}, "batch_size", "100"),
    ],
}
CASES = [
    pytest.param(*case, id=f"{family}: {case[0]} {case[1]}")
    for family, cases in BAD_HYPERPARAMETERS.items()
    for case in cases
]


@pytest.mark.parametrize(("algo", "hyperparameters", "key", "shown"), CASES)
def test_bad_hyperparameters_fail_before_training_and_leave_no_folder(
    tmp_path, algo, hyperparameters, key, shown
):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=f"bad {algo} hyperparameters") as error:
        train(algo, "open", 160, 0, out, n_envs=1, hyperparameters=hyperparameters)
    message = str(error.value)
    assert len(message.splitlines()) == 1
    assert f"{key}=" in message and shown in message, message
    assert not out.exists()


@pytest.mark.parametrize(
    ("hp", "key"),
    [
        ("n_steps=0", "n_steps"),
        ("learning_rate=fast", "learning_rate"),
        ("gamma=1.5", "gamma"),
        ("n_epochs=4", "n_epochs"),  # a PPO key given to SAC
        ("batch_size=1e9", "batch_size"),
    ],
)
def test_the_command_line_gives_one_line_naming_the_key(tmp_path, capsys, hp, key):
    out = tmp_path / "run"
    argv = ["train", "--algo", "sac", "--scenario", "open", "--timesteps", "100", "--out",
            str(out), "--envs", "1", "--hp", hp, "--quiet"]  # fmt: skip
    if key == "batch_size":  # too large for PPO's rollout of 256 steps x 5 robots
        argv[2] = "ppo"
    err = _one_line_error(argv, capsys)
    assert f"{key}=" in err, err
    assert not out.exists()


def test_a_key_given_twice_is_refused(tmp_path, capsys):
    argv = ["train", "--algo", "ppo", "--scenario", "open", "--timesteps", "100", "--out",
            str(tmp_path / "run"), "--hp", "n_steps=32", "--hp", "n_steps=64"]  # fmt: skip
    assert "n_steps" in _one_line_error(argv, capsys)
    assert not (tmp_path / "run").exists()


def test_good_values_are_normalised_for_sb3():
    checked = check_hyperparameters(
        "sac", {"buffer_size": 2e3, "train_freq": [4, "episode"], "ent_coef": "auto_0.1"}
    )
    assert checked == {"buffer_size": 2000, "train_freq": (4, "episode"), "ent_coef": "auto_0.1"}
    assert type(checked["buffer_size"]) is int
    assert check_hyperparameters("ppo", {"learning_rate": 1.0}) == {"learning_rate": 1.0}


def test_a_policy_kwarg_sb3_rejects_fails_at_construction_before_the_folder(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=r"bad ppo hyperparameters.*warp"):
        _tiny(out, hyperparameters=TINY_PPO | {"policy_kwargs": {"warp": 1}})
    assert not out.exists()


@pytest.mark.parametrize("where", ["a file", "under a file"])
def test_an_output_folder_that_cannot_be_written_is_refused_first(tmp_path, where):
    blocker = tmp_path / "taken"
    blocker.write_text("mine\n")
    out = blocker if where == "a file" else blocker / "run"
    with pytest.raises(ValueError, match="taken"):
        _tiny(out, hyperparameters=TINY_PPO)
    assert blocker.read_text() == "mine\n"


def test_overwrite_never_replaces_a_model_zip_vform_did_not_write(tmp_path):
    (tmp_path / "model.zip").write_bytes(b"someone's archive")
    with pytest.raises(ValueError, match="did not write"):
        _tiny(tmp_path, hyperparameters=TINY_PPO, overwrite=True)
    assert (tmp_path / "model.zip").read_bytes() == b"someone's archive"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]


def test_resume_with_a_conflicting_hyperparameter_is_an_error(tmp_path):
    first = tmp_path / "first"
    _tiny(first, hyperparameters=TINY_PPO)
    checkpoint = first / "checkpoints" / "ppo_160_steps.zip"
    assert checkpoint.is_file()
    out = tmp_path / "resumed"
    with pytest.raises(ValueError, match="--resume keeps") as error:
        _tiny(out, 320, resume=checkpoint, hyperparameters={"learning_rate": 5e-4, "n_steps": 32})
    message = str(error.value)
    assert "learning_rate=0.0005 given, 0.001 in the checkpoint" in message, message
    assert "n_steps" not in message  # the same value as the checkpoint's is no conflict
    assert not out.exists()
    # Re-stating the checkpoint's values resumes.
    resumed = _tiny(out, 320, resume=checkpoint, hyperparameters=TINY_PPO)
    assert resumed.model.num_timesteps == 320


def test_torch_threads_are_set_for_training_and_recorded(tmp_path, capsys):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        argv = ["train", "--algo", "ppo", "--scenario", "open", "--timesteps", "160", "--out",
                str(tmp_path), "--envs", "1", "--max-steps", "40", "--hp", "n_steps=32",
                "--hp", "batch_size=80", "--hp", "n_epochs=2", "--torch-threads", "1",
                "--quiet"]  # fmt: skip
        assert main(argv) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    summary = json.loads((tmp_path / "train.json").read_text())
    assert summary["torch_threads"] == 1


@pytest.mark.parametrize("threads", [0, -1, 1.5, True])
def test_bad_thread_counts_are_refused(tmp_path, threads):
    with pytest.raises(ValueError, match="torch_threads"):
        _tiny(tmp_path / "run", torch_threads=threads)
    assert not (tmp_path / "run").exists()


def test_the_trained_policy_kinds_are_the_algorithms_vform_train_knows():
    # vform_eval names them without importing SB3 (so `vform run --policy dmpc` loads no
    # torch): the two lists must stay one.
    assert tuple(ALGORITHMS) == TRAINED_KINDS
    parser = build_parser()
    for kind in TRAINED_KINDS:
        argv = ["train", "--algo", kind, "--scenario", "open", "--timesteps", "1", "--out", "x"]
        assert parser.parse_args(argv).algo == kind
