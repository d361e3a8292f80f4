"""``rllib:DIR`` never unpickles the checkpoint: the module is rebuilt from the run's
train.json and only its weights are read, as arrays. A class_and_ctor_args.pkl whose payload
would create a marker loads without the marker appearing; a module_state.pkl with one, or a
checkpoint without train.json, is refused in one line that names --trust-pickle, which is
what lets RLlib restore it itself. No Ray is started: the checkpoint is an RLModule saved in
the layout of a ``vform train --backend rllib`` run folder."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from support import Payload, one_line

import vform_env
from baselines.provenance import env_options
from baselines.rllib import CHECKPOINT
from baselines.rllib_policy import RLlibPolicy, load_rllib, rebuild_module
from baselines.safe_load import UnsafeModelError
from vform_cli.main import main

HIDDEN = {"fcnet_hiddens": [16, 16]}
_MODULE = Path(CHECKPOINT, "learner_group", "learner", "rl_module", "shared")


def _env():
    return vform_env.parallel_env("open", max_steps=3)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, object]:
    """A run folder of a PPO module with random weights, and that module."""
    out = tmp_path_factory.mktemp("rllib") / "run"
    env = _env()
    module = rebuild_module("ppo", {"lr": 1e-3, **HIDDEN}, env)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.3)
    # The learner's MultiRLModule, as an Algorithm checkpoint holds it.
    multi = MultiRLModule(rl_module_specs={})
    multi.add_module("shared", module)
    multi.save_to_path(str((out / _MODULE.parent).resolve()))
    (out / CHECKPOINT / "rllib_checkpoint.json").write_text('{"type": "Algorithm"}')
    summary = {
        "algo": "ppo",
        "backend": "rllib",
        "hyperparameters": {"lr": 1e-3, **HIDDEN},
        "env_options": env_options(env),
    }
    (out / "train.json").write_text(json.dumps(summary))
    return out, module


def _actions(policy, env) -> dict:
    observations, infos = env.reset(seed=4)
    return policy.act(observations, infos)


def _copy(run: Path, target: Path) -> Path:
    shutil.copytree(run, target)
    return target


def test_the_rebuilt_module_acts_as_the_saved_one(run):
    folder, module = run
    env = _env()
    loaded = load_rllib("rllib", folder, [env])
    reference = RLlibPolicy.bind(module, env)
    expected, got = _actions(reference, env), _actions(loaded, env)
    assert expected.keys() == got.keys()
    for agent in expected:
        np.testing.assert_array_equal(got[agent], expected[agent])


def test_a_payload_in_class_and_ctor_args_never_runs(run, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    marker = tmp_path / "marker"
    for ctor in (folder / _MODULE / "class_and_ctor_args.pkl", folder / _MODULE.parent / "x.pkl"):
        ctor.write_bytes(pickle.dumps(Payload(marker)))
    env = _env()
    policy = load_rllib("rllib", folder, [env])
    assert not marker.exists()
    reference = RLlibPolicy.bind(run[1], env)
    np.testing.assert_array_equal(
        np.stack(list(_actions(policy, env).values())),
        np.stack(list(_actions(reference, env).values())),
    )
    assert not marker.exists()


def test_a_payload_in_the_weights_is_refused(run, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    marker = tmp_path / "marker"
    state = folder / _MODULE / "module_state.pkl"
    state.write_bytes(pickle.dumps({"pi.net.mlp.0.weight": Payload(marker)}))
    with pytest.raises(UnsafeModelError) as exc:
        load_rllib("rllib", folder, [_env()])
    assert len(str(exc.value).splitlines()) == 1
    assert str(state) in str(exc.value) and "--trust-pickle" in str(exc.value)
    assert not marker.exists()


def test_weights_of_another_network_are_refused(run, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    summary = json.loads((folder / "train.json").read_text())
    summary["hyperparameters"]["fcnet_hiddens"] = [32, 32]
    (folder / "train.json").write_text(json.dumps(summary))
    with pytest.raises(ValueError, match=r"do not fit the ppo module .*\(16, 45\) in the file"):
        load_rllib("rllib", folder, [_env()])


def test_without_train_json_only_trust_pickle_loads_it(run, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    (folder / "train.json").unlink()
    env = _env()
    with pytest.raises(UnsafeModelError) as exc:
        load_rllib("rllib", folder, [env])
    text = str(exc.value)
    assert len(text.splitlines()) == 1 and "no train.json" in text and "--trust-pickle" in text
    with pytest.warns(UserWarning, match="no train.json"):
        trusted = load_rllib("rllib", folder, [env], trust_pickle=True)
    reference = RLlibPolicy.bind(run[1], env)
    np.testing.assert_array_equal(
        np.stack(list(_actions(trusted, env).values())),
        np.stack(list(_actions(reference, env).values())),
    )


def test_vform_run_refuses_an_untrusted_checkpoint_in_one_line(run, tmp_path, capsys):
    folder = _copy(run[0], tmp_path / "run")
    (folder / "train.json").unlink()
    marker = tmp_path / "marker"
    (folder / _MODULE / "class_and_ctor_args.pkl").write_bytes(pickle.dumps(Payload(marker)))
    argv = ["run", "--scenario", "open", "--max-steps", "3", "--policy", f"rllib:{folder}"]
    line = one_line(capsys, main([*argv, "--out", str(tmp_path / "r"), "--quiet"]), "no train.json")
    assert "--trust-pickle" in line
    assert not marker.exists() and not (tmp_path / "r").exists()
