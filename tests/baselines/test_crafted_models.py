"""Every command that loads a model someone else saved, given one crafted to create a marker
file when unpickled: ``vform run --policy ppo:FILE`` (a file and a training folder), ``vform
compare --policies bc:FILE``, ``vform train --init FILE`` and ``--resume FILE``, and the
``VecNormalize`` pickle beside a checkpoint. The marker never appears: the pickled entry is
replaced from data (the command goes on), or the file is refused in one line (exit 2);
``--trust-pickle`` is the only way to let SB3 unpickle it."""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import cloudpickle
import pytest
from support import Payload

from baselines.train import train
from vform_cli.main import main

TINY_PPO = {"n_steps": 32, "batch_size": 80, "n_epochs": 2}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A tiny PPO training on `open` under the paper reward (so that its checkpoints hold
    reward statistics): model.zip, train.json, checkpoints/ppo_160_steps.{zip,json}."""
    out = tmp_path_factory.mktemp("trained") / "run"
    train(
        "ppo",
        "open",
        160,
        seed=0,
        out_dir=out,
        n_envs=1,
        max_steps=40,
        progress=False,
        checkpoint_every=160,
        hyperparameters=TINY_PPO,
        overrides={"reward": "paper"},
    )
    return out


def _poison(source: Path, target: Path, marker: Path, entry: str = "observation_space") -> Path:
    """``source`` with the pickled ``entry`` of its data replaced by the payload."""
    with zipfile.ZipFile(source) as archive:
        content = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(content["data"])
    data[entry][":serialized:"] = base64.b64encode(cloudpickle.dumps(Payload(marker))).decode()
    content["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, blob in content.items():
            archive.writestr(name, blob)
    return target


@pytest.fixture()
def crafted(trained, tmp_path) -> tuple[Path, Path]:
    """A copy of the training whose model.zip and checkpoint carry the payload, and the
    marker the payload would create."""
    folder = tmp_path / "shared"
    shutil.copytree(trained, folder)
    marker = tmp_path / "marker"
    for model in (folder / "model.zip", folder / "checkpoints" / "ppo_160_steps.zip"):
        _poison(model, model, marker)
    return folder, marker


def _ok(argv: list[str], capsys) -> None:
    assert main(argv) == 0, capsys.readouterr().err
    capsys.readouterr()


def test_vform_run_replaces_the_payload_of_a_file_and_of_a_folder(crafted, tmp_path, capsys):
    folder, marker = crafted
    for i, spec in enumerate((f"ppo:{folder / 'model.zip'}", f"ppo:{folder}")):
        out = tmp_path / f"run{i}"
        _ok(["run", "--scenario", "open", "--policy", spec, "--max-steps", "5", "--out", str(out),
             "--quiet"], capsys)  # fmt: skip
        assert not marker.exists()


def test_vform_compare_replaces_the_payload(crafted, tmp_path, capsys):
    folder, marker = crafted
    argv = ["compare", "--suite", "smoke", "--policy", f"bc:{folder / 'model.zip'}",
            "--max-steps", "5", "--no-plots", "--out", str(tmp_path / "cmp")]  # fmt: skip
    _ok(argv, capsys)
    assert not marker.exists()


def test_train_init_and_resume_replace_the_payload(crafted, tmp_path, capsys):
    folder, marker = crafted
    common = ["--scenario", "open", "--envs", "1", "--max-steps", "40", "--quiet",
              "--hp", "n_steps=32", "--hp", "batch_size=80", "--hp", "n_epochs=2"]  # fmt: skip
    _ok(["train", "--algo", "ppo", *common, "--timesteps", "160", "--set", "reward=paper",
         "--init", str(folder), "--out", str(tmp_path / "init")], capsys)  # fmt: skip
    assert not marker.exists()
    checkpoint = folder / "checkpoints" / "ppo_160_steps.zip"
    _ok(["train", "--algo", "ppo", *common, "--timesteps", "320", "--set", "reward=paper",
         "--resume", str(checkpoint), "--out", str(tmp_path / "resume")], capsys)  # fmt: skip
    assert not marker.exists()


def test_a_pickled_vecnormalize_beside_a_checkpoint_is_refused(crafted, tmp_path, capsys):
    folder, marker = crafted
    checkpoint = folder / "checkpoints" / "ppo_160_steps.zip"
    (folder / "checkpoints" / "ppo_vecnormalize_160_steps.json").unlink()
    legacy = folder / "checkpoints" / "ppo_vecnormalize_160_steps.pkl"
    legacy.write_bytes(pickle.dumps(Payload(marker)))
    argv = ["train", "--algo", "ppo", "--scenario", "open", "--envs", "1", "--max-steps", "40",
            "--quiet", "--timesteps", "320", "--set", "reward=paper", "--hp", "n_steps=32",
            "--hp", "batch_size=80", "--hp", "n_epochs=2", "--resume", str(checkpoint),
            "--out", str(tmp_path / "resume")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--trust-pickle" in err and legacy.name in err, err
    assert not marker.exists()


def test_checkpoints_keep_the_reward_statistics_as_json(trained):
    saved = json.loads((trained / "checkpoints" / "ppo_vecnormalize_160_steps.json").read_text())
    assert saved["norm_reward"] is True and saved["norm_obs"] is False
    assert not list((trained / "checkpoints").glob("*.pkl"))


def test_a_payload_runs_only_with_trust_pickle(crafted, tmp_path, capsys):
    """The opt-in is real: SB3's own loader runs the payload (which is why it is off)."""
    folder, marker = crafted
    argv = ["run", "--scenario", "open", "--policy", f"ppo:{folder}", "--max-steps", "5",
            "--out", str(tmp_path / "run"), "--quiet", "--trust-pickle"]  # fmt: skip
    main(argv)
    capsys.readouterr()
    assert marker.exists()
