"""``vform train`` input checks: bad hyperparameters, output folders, --resume with --hp,
and torch's thread count — every refusal happens before training and leaves no folder; and
what in an output folder a training may replace: only what vform train wrote (files of
anyone else's survive byte-identical), the whole earlier training with --overwrite, put back
if the new one fails."""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from support import file_tree as _tree

from baselines import train as train_module
from baselines.hyperparameters import check_hyperparameters
from baselines.sb3 import ALGORITHMS, IMITATION_ALGOS
from baselines.train import train
from vform_cli import train_cmd
from vform_cli.main import build_parser, main
from vform_eval.policies import TRAINED_KINDS
from vform_io.paths import OutputFolderError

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
    assert "learning_rate=0.0005 given, 0.0003 in the checkpoint" in message, message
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
    # vform_eval and the CLI name them without importing SB3 (so `vform run --policy dmpc`
    # loads no torch): the lists must stay one. bc / dagger are imitation's (PPO models).
    assert IMITATION_ALGOS == train_cmd.IMITATION_ALGOS
    assert set(ALGORITHMS) == {*TRAINED_KINDS, *IMITATION_ALGOS}
    assert set(TRAINED_KINDS) <= set(ALGORITHMS)
    parser = build_parser()
    for kind in ALGORITHMS:
        argv = ["train", "--algo", kind, "--scenario", "open", "--timesteps", "1", "--out", "x"]
        assert parser.parse_args(argv).algo == kind


# --- What in the output folder vform train may replace ------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished tiny training: model.zip, train.json, tb/ppo_1, checkpoints/ppo_160_*."""
    out = tmp_path_factory.mktemp("trained") / "run"
    _tiny(out, hyperparameters=TINY_PPO)
    return out


def _copy_of(trained: Path, where: Path) -> Path:
    """The finished training copied to ``where``, beside files of the folder's owner."""
    shutil.copytree(trained, where)
    (where / "notes.txt").write_text("my notes\n")
    (where / "data").mkdir()
    (where / "data" / "x.bin").write_bytes(bytes(range(256)))
    return where


@pytest.fixture()
def no_training(monkeypatch):
    """Makes `vform train` fail loudly if it ever gets as far as building the envs."""

    def started(*args, **kwargs):
        raise AssertionError("training started before the output folder was checked")

    monkeypatch.setattr(train_module, "make_training_env", started)


CLI = ["train", "--algo", "ppo", "--scenario", "open", "--timesteps", "64", "--hp", "n_steps=32",
       "--hp", "batch_size=32", "--envs", "1", "--vec", "inproc", "--quiet"]  # fmt: skip


@pytest.mark.parametrize(
    "content",
    ['{"my": "config"}', "[1, 2]", "not json", '{"algo": "ppo", "timesteps": 64}'],
    ids=["object", "list", "text", "few-keys"],
)
def test_a_train_json_vform_did_not_write_is_never_replaced(tmp_path, capsys, no_training, content):
    # echo '{"my":"config"}' > proj/train.json; vform train ... --out proj
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "train.json").write_text(content)
    (proj / "notes.txt").write_text("mine\n")
    before = _tree(tmp_path)
    for extra in ([], ["--overwrite"]):
        err = _one_line_error([*CLI, "--out", str(proj), *extra], capsys)
        assert "train.json was not written by vform train" in err, err
    # Nor does it vouch for a model.zip beside it.
    (proj / "model.zip").write_bytes(b"PK\x03\x04someone's model")
    before = _tree(tmp_path)
    err = _one_line_error([*CLI, "--out", str(proj), "--overwrite"], capsys)
    assert "train.json was not written by vform train" in err, err
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("name", ["model.zip", "train.json", "checkpoints", "tb"])
def test_symbolic_links_in_the_output_folder_are_refused(
    tmp_path, trained, capsys, no_training, name
):
    proj = _copy_of(trained, tmp_path / "proj")
    target = tmp_path / f"elsewhere_{name}"
    (proj / name).rename(target)
    (proj / name).symlink_to(target, target_is_directory=target.is_dir())
    before = _tree(tmp_path)
    for extra in ([], ["--overwrite"]):
        err = _one_line_error([*CLI, "--out", str(proj), *extra], capsys)
        assert f"its {name} is a symbolic link" in err, err
    assert _tree(tmp_path) == before


def test_a_finished_training_is_kept_without_overwrite(tmp_path, trained, no_training):
    proj = _copy_of(trained, tmp_path / "proj")
    before = _tree(tmp_path)
    with pytest.raises(FileExistsError, match=r"model.zip already exists \(pass --overwrite"):
        _tiny(proj, hyperparameters=TINY_PPO)
    (proj / "model.zip").unlink()  # a train.json alone is a training too
    before = _tree(tmp_path)
    with pytest.raises(FileExistsError, match=r"train.json already exists \(pass --overwrite"):
        _tiny(proj, hyperparameters=TINY_PPO)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    ("plant", "shown"),
    [
        (lambda p: (p / "checkpoints" / "best.zip").write_bytes(b"mine"), "checkpoints/best.zip"),
        (lambda p: (p / "tb" / "ppo_1" / "notes.txt").write_text("mine"), "tb/ppo_1/notes.txt"),
        (lambda p: (p / "tb" / "my_runs").mkdir(), "tb/my_runs"),
    ],
)
def test_overwrite_refuses_a_training_with_files_vform_did_not_write(
    tmp_path, trained, no_training, plant, shown
):
    proj = _copy_of(trained, tmp_path / "proj")
    plant(proj)
    before = _tree(tmp_path)
    with pytest.raises(OutputFolderError, match=f"files vform did not write \\({shown}\\)"):
        _tiny(proj, hyperparameters=TINY_PPO, overwrite=True)
    assert _tree(tmp_path) == before


def test_tb_and_checkpoints_without_a_train_json_are_not_taken_for_vforms(
    tmp_path, trained, no_training
):
    proj = _copy_of(trained, tmp_path / "proj")
    (proj / "train.json").unlink()
    (proj / "model.zip").unlink()
    before = _tree(tmp_path)
    for overwrite in (False, True):
        with pytest.raises(OutputFolderError, match=r"but no train\.json of vform's"):
            _tiny(proj, hyperparameters=TINY_PPO, overwrite=overwrite)
    assert _tree(tmp_path) == before


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_overwrite_replaces_the_whole_earlier_training(tmp_path, trained):
    proj = _copy_of(trained, tmp_path / "proj")
    old = _tree(proj)
    # No checkpoint this time: none of the earlier run's may be left for a later --resume.
    result = _tiny(proj, hyperparameters=TINY_PPO, overwrite=True, checkpoint_every=10**6)
    new = _tree(proj)
    assert not list((proj / "checkpoints").iterdir())  # made by SB3's callback, empty
    assert [key for key in new if key.startswith("tb/")] != [k for k in old if k.startswith("tb/")]
    assert len([key for key in new if "tfevents" in key]) == 1  # the new run's only
    assert new["model.zip"] != old["model.zip"]
    assert json.loads((proj / "train.json").read_text()) == json.loads(json.dumps(result.summary))
    assert {k: new[k] for k in ("notes.txt", "data", "data/x.bin")} == {
        k: old[k] for k in ("notes.txt", "data", "data/x.bin")
    }
    assert _hidden(proj) == []  # no aside, no temporary file left


@pytest.mark.parametrize("failure", ["ctrl-c while learning", "disk full when saving"])
def test_an_interrupted_overwrite_keeps_the_earlier_training(
    tmp_path, trained, monkeypatch, failure
):
    proj = _copy_of(trained, tmp_path / "proj")
    before = _tree(tmp_path)
    if failure == "ctrl-c while learning":

        def learn(model, plan, num_slots, progress):
            (plan.out_dir / "checkpoints").mkdir(exist_ok=True)
            (plan.out_dir / "checkpoints" / "ppo_999_steps.zip").write_bytes(b"PK\x03\x04new")
            raise KeyboardInterrupt

        monkeypatch.setattr(train_module, "_learn", learn)
        expected = KeyboardInterrupt
    else:

        def full(handle):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(os, "fsync", full)
        expected = OSError
    with pytest.raises(expected):
        _tiny(proj, hyperparameters=TINY_PPO, overwrite=True)
    assert _tree(tmp_path) == before


def test_resume_in_place_writes_the_model_and_train_json_whole(tmp_path, trained, monkeypatch):
    proj = _copy_of(trained, tmp_path / "proj")
    checkpoint = proj / "checkpoints" / "ppo_160_steps.zip"
    kept = {k: v for k, v in _tree(proj).items() if k in ("model.zip", "train.json")}

    def full(handle):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(os, "fsync", full)
        with pytest.raises(OSError, match="No space"):
            _tiny(proj, 320, resume=checkpoint, hyperparameters=TINY_PPO)
    assert {k: v for k, v in _tree(proj).items() if k in ("model.zip", "train.json")} == kept
    assert _hidden(proj) == []
    # --resume still continues in place, keeping the earlier summary.
    earlier = json.loads((proj / "train.json").read_text())
    resumed = _tiny(proj, 320, resume=checkpoint, hyperparameters=TINY_PPO)
    assert resumed.model.num_timesteps == 320 and resumed.summary["previous"] == earlier
    assert json.loads((proj / "train.json").read_text())["previous"] == earlier


def test_an_unexpanded_tilde_is_refused(tmp_path, monkeypatch, capsys, no_training):
    monkeypatch.chdir(tmp_path)
    err = _one_line_error([*CLI, "--out", "~/runs/ppo"], capsys)
    assert "the shell did not expand" in err, err
    assert list(tmp_path.iterdir()) == []


def test_reward_scaling_is_chosen_and_recorded(tmp_path, capsys):
    assert train_cmd.REWARD_SCALINGS == train_module.REWARD_SCALINGS
    scaled = _tiny(tmp_path / "scaled", hyperparameters=TINY_PPO, reward_scaling="running-std")
    assert scaled.summary["reward_scaling"] == "running return std"
    assert list((tmp_path / "scaled" / "checkpoints").glob("*_vecnormalize_*.json"))
    plain = _tiny(tmp_path / "plain", hyperparameters=TINY_PPO)  # auto: the learning reward
    assert plain.summary["reward_scaling"] is None
    with pytest.raises(ValueError, match="reward_scaling must be one of auto, running-std"):
        _tiny(tmp_path / "bad", reward_scaling="std")
    assert not (tmp_path / "bad").exists()
    argv = ["train", "--algo", "ppo", "--scenario", "open", "--timesteps", "64", "--backend",
            "rllib", "--reward-scaling", "none", "--out", str(tmp_path / "rllib")]  # fmt: skip
    err = _one_line_error(argv, capsys)
    assert err.endswith("--reward-scaling is a --backend sb3 option"), err


def test_a_training_that_failed_on_a_full_disk_does_not_block_its_rerun(
    tmp_path, capsys, monkeypatch
):
    # The disk fills while the model is written: tb/ and checkpoints/ are left (a later
    # --resume may want them); the folder says they are vform's, so --overwrite replaces them.
    proj = tmp_path / "proj"
    real = train_module.TrainingWrite.install_model

    def full(self, save):
        raise OSError(errno.ENOSPC, "No space left on device", str(self.out_dir / "model.zip"))

    monkeypatch.setattr(train_module.TrainingWrite, "install_model", full)
    argv = ["train", "--algo", "ppo", "--scenario", "open", "--timesteps", "160", "--hp",
            "n_steps=32", "--hp", "batch_size=80", "--hp", "n_epochs=2", "--envs", "1",
            "--max-steps", "40", "--checkpoint-every", "160", "--quiet"]  # fmt: skip
    argv += ["--out", str(proj)]
    assert "No space left on device" in _one_line_error(argv, capsys)
    assert {"tb", "checkpoints"} <= {p.name for p in proj.iterdir()}
    assert not (proj / "train.json").exists()
    left = _tree(proj)
    monkeypatch.setattr(train_module.TrainingWrite, "install_model", real)
    err = _one_line_error(argv, capsys)
    assert "a vform training that did not finish" in err and "--overwrite" in err, err
    assert _tree(proj) == left
    assert main([*argv, "--overwrite"]) == 0
    after = _tree(proj)
    assert "model.zip" in after and "train.json" in after
    assert not [name for name in after if name.startswith(".")]  # no mark, no aside left
    assert len([name for name in after if "tfevents" in name]) == 1  # the new run's only


def test_tb_and_checkpoints_of_someone_else_beside_a_forged_mark_are_still_refused(
    tmp_path, trained, no_training
):
    proj = _copy_of(trained, tmp_path / "proj")
    (proj / "train.json").unlink()
    (proj / "model.zip").unlink()
    (proj / ".vform-unfinished-training").write_text("anything\n")  # not the text vform writes
    with pytest.raises(OutputFolderError, match=r"but no train\.json of vform's"):
        _tiny(proj, hyperparameters=TINY_PPO, overwrite=True)
    (proj / ".vform-unfinished-training").unlink()
    train_module.TrainingWrite(train_module.check_training_output(tmp_path / "x", "sb3")).start()
    shutil.copy(tmp_path / "x" / ".vform-unfinished-training", proj)
    (proj / "checkpoints" / "best.zip").write_bytes(b"mine")
    with pytest.raises(OutputFolderError, match=r"files vform did not write"):
        _tiny(proj, hyperparameters=TINY_PPO, overwrite=True)
