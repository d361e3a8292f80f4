"""No code from data: a saved SB3 model, VecNormalize statistics or an RLlib checkpoint
whose pickles would create a marker file is loaded without the marker ever appearing
(every pickled entry replaced from data), or refused in one line that names the file and
the part at fault; a pickle is unpickled only with trust_pickle."""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import zipfile
from pathlib import Path

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from support import Payload

from baselines.safe_load import (
    UnsafeModelError,
    load_array_pickle,
    load_normalisation,
    load_pickled_normalisation,
    load_pickled_replay_buffer,
    load_sb3,
    save_normalisation,
)


class _Tiny(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    action_space = gym.spaces.Box(
        np.array([-1, -1, -0.7853982], np.float32), np.array([1, 1, 0.7853982], np.float32)
    )

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.normal(size=5).astype(np.float32), {}

    def step(self, action):
        obs = self.np_random.normal(size=5).astype(np.float32)
        return obs, float(obs[0]), False, False, {}


def _one_line(exc: pytest.ExceptionInfo, *parts: str) -> str:
    text = str(exc.value)
    assert len(text.splitlines()) == 1, text
    for part in parts:
        assert part in text, text
    return text


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("models")
    made = {}
    for cls in (PPO, SAC):
        kwargs = {"n_steps": 16, "batch_size": 16} if cls is PPO else {"learning_starts": 0}
        model = cls("MlpPolicy", _Tiny(), seed=0, device="cpu", **kwargs)
        model.learn(32)
        made[cls.__name__] = folder / f"{cls.__name__}.zip"
        model.save(made[cls.__name__])
    return made


def _rewrite(source: Path, target: Path, data=None, members: dict | None = None) -> Path:
    """A copy of the model ``source`` with its data changed by ``data(dict)`` and members
    replaced by ``members``."""
    with zipfile.ZipFile(source) as archive:
        content = {name: archive.read(name) for name in archive.namelist()}
    if data is not None:
        parsed = json.loads(content["data"])
        data(parsed)
        content["data"] = json.dumps(parsed).encode()
    content.update(members or {})
    with zipfile.ZipFile(target, "w") as archive:
        for name, blob in content.items():
            archive.writestr(name, blob)
    return target


def _serialized(marker: Path) -> str:
    return base64.b64encode(cloudpickle.dumps(Payload(marker))).decode()


def _observations() -> np.ndarray:
    return np.random.default_rng(1).normal(size=(8, 5)).astype(np.float32)


@pytest.mark.parametrize("algo", [PPO, SAC])
def test_a_model_loads_as_sb3_loads_it_with_nothing_unpickled(models, algo):
    path = models[algo.__name__]
    ours = load_sb3(algo, path, device="cpu")
    theirs = algo.load(path, device="cpu")
    assert ours.observation_space == theirs.observation_space
    assert ours.action_space == theirs.action_space
    assert type(ours.policy) is type(theirs.policy)
    obs = _observations()
    np.testing.assert_array_equal(
        ours.predict(obs, deterministic=True)[0], theirs.predict(obs, deterministic=True)[0]
    )


@pytest.mark.parametrize("algo", [PPO, SAC])
@pytest.mark.parametrize(
    "entry", ["observation_space", "action_space", "policy_class", "_last_obs", "lr_schedule"]
)
def test_a_payload_in_an_entry_vform_replaces_never_runs(models, tmp_path, algo, entry):
    marker = tmp_path / "marker"

    def poison(data):
        data[entry][":serialized:"] = _serialized(marker)

    path = _rewrite(models[algo.__name__], tmp_path / "model.zip", poison)
    model = load_sb3(algo, path, device="cpu")
    assert not marker.exists()
    expected = algo.load(models[algo.__name__], device="cpu")
    obs = _observations()
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], expected.predict(obs, deterministic=True)[0]
    )


def test_a_pickled_entry_vform_cannot_rebuild_is_refused(models, tmp_path):
    marker = tmp_path / "marker"

    def poison(data):
        data["policy_kwargs"] = {":type:": "<class 'dict'>", ":serialized:": _serialized(marker)}

    path = _rewrite(models["PPO"], tmp_path / "model.zip", poison)
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, path, device="cpu")
    _one_line(exc, str(path), "'policy_kwargs'", "--trust-pickle")
    assert not marker.exists()


def test_a_policy_class_of_another_module_is_refused(models, tmp_path):
    marker = tmp_path / "marker"

    def poison(data):
        data["policy_class"] = {"__module__": "os", ":serialized:": _serialized(marker)}

    path = _rewrite(models["PPO"], tmp_path / "model.zip", poison)
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, path, device="cpu")
    _one_line(exc, str(path), "policy class is from os")
    assert not marker.exists()


@pytest.mark.parametrize("member", ["policy.pth", "pytorch_variables.pth", "policy.optimizer.pth"])
def test_a_pth_member_that_is_not_plain_weights_is_refused(models, tmp_path, member):
    marker = tmp_path / "marker"
    buffer = io.BytesIO()
    torch.save({"weights": Payload(marker)}, buffer)
    path = _rewrite(models["PPO"], tmp_path / "model.zip", members={member: buffer.getvalue()})
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, path, device="cpu")
    _one_line(exc, str(path), f"{member} is not plain weights")
    assert not marker.exists()


def test_training_only_entries_need_their_value_to_resume(models, tmp_path):
    def opaque(data):
        data["clip_range"]["value_schedule"] = "<function schedule at 0x1>"

    path = _rewrite(models["PPO"], tmp_path / "model.zip", opaque)
    assert load_sb3(PPO, path, device="cpu").clip_range(1.0) == 0.2  # predict never uses it
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, path, device="cpu", for_training=True)
    _one_line(exc, "'clip_range'", "give clip_range")
    resumed = load_sb3(
        PPO, path, device="cpu", for_training=True, custom_objects={"clip_range": 0.1}
    )
    assert resumed.clip_range(1.0) == 0.1
    # SAC's train_freq is a pickled namedtuple without readable fields.
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(SAC, models["SAC"], device="cpu", for_training=True)
    _one_line(exc, "'train_freq'", "give train_freq")
    sac = load_sb3(
        SAC, models["SAC"], device="cpu", for_training=True, custom_objects={"train_freq": 4}
    )
    assert (sac.train_freq.frequency, sac.train_freq.unit.value) == (4, "step")


def test_spaces_given_are_checked_against_the_file(models):
    env = _Tiny()
    model = load_sb3(
        PPO,
        models["PPO"],
        device="cpu",
        observation_space=env.observation_space,
        action_space=env.action_space,
    )
    assert model.action_space is env.action_space
    wider = gym.spaces.Box(-2.0, 2.0, (3,), np.float32)
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, models["PPO"], device="cpu", action_space=wider)
    _one_line(exc, "action space has other bounds")
    longer = gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, models["PPO"], device="cpu", observation_space=longer)
    _one_line(exc, "shape (5,)", "shape (7,)")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"not a zip", "not a zip archive"),
        (b"", "not a zip archive"),
        ("flip", "is damaged"),
        ("no data", "no data member"),
        ("deep", "its data is not JSON"),
    ],
)
def test_a_file_that_is_not_a_model_is_one_line(models, tmp_path, content, message):
    path = tmp_path / "model.zip"
    if content == "flip":
        blob = bytearray(models["PPO"].read_bytes())
        with zipfile.ZipFile(models["PPO"]) as archive:
            info = archive.getinfo("policy.pth")
        # A byte in the middle of the member's stored data (past its local header and
        # that header's extra field).
        extra = int.from_bytes(blob[info.header_offset + 28 : info.header_offset + 30], "little")
        start = info.header_offset + 30 + len(info.filename) + extra
        blob[start + info.compress_size // 2] ^= 0xFF
        path.write_bytes(bytes(blob))
    elif content == "no data":
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("policy.pth", b"")
    elif content == "deep":
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("data", "[" * 100_000)
    else:
        path.write_bytes(content)
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, path, device="cpu")
    _one_line(exc, str(path), message)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "model.zip"
    os.mkfifo(fifo)
    with pytest.raises(UnsafeModelError) as exc:
        load_sb3(PPO, fifo, device="cpu")
    _one_line(exc, "not a regular file")


def _normalised(steps: int = 20) -> VecNormalize:
    venv = VecNormalize(DummyVecEnv([_Tiny, _Tiny]), clip_obs=7.0, gamma=0.9)
    venv.seed(0)
    venv.reset()
    for _ in range(steps):
        venv.step(np.zeros((2, 3), np.float32))
    return venv


def test_normalisation_round_trips_through_json(tmp_path):
    venv = _normalised()
    path = save_normalisation(venv, tmp_path / "vecnormalize.json")
    loaded = load_normalisation(path, DummyVecEnv([_Tiny, _Tiny]))
    for name in ("mean", "var", "count"):
        np.testing.assert_array_equal(getattr(loaded.obs_rms, name), getattr(venv.obs_rms, name))
        np.testing.assert_array_equal(getattr(loaded.ret_rms, name), getattr(venv.ret_rms, name))
    for name in ("clip_obs", "clip_reward", "gamma", "epsilon", "norm_obs", "norm_reward"):
        assert getattr(loaded, name) == getattr(venv, name)
    obs = _observations()[:2]
    np.testing.assert_array_equal(loaded.normalize_obs(obs), venv.normalize_obs(obs))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.update(gamma="0.9"), "gamma must be a number > 0"),
        (lambda d: d.update(norm_obs=1), "norm_obs must be true or false"),
        (lambda d: d["obs_rms"].update(mean=[0.0, 1.0]), "obs_rms has shape (2,)"),
        (lambda d: d["ret_rms"].update(var=-1.0), "ret_rms must be finite, its var >= 0"),
        (lambda d: d.pop("vform_normalisation"), "not a normalisation file of vform's"),
    ],
)
def test_a_bad_normalisation_file_is_one_line(tmp_path, change, message):
    path = save_normalisation(_normalised(2), tmp_path / "n.json")
    content = json.loads(path.read_text())
    change(content)
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError) as exc:
        load_normalisation(path, DummyVecEnv([_Tiny, _Tiny]))
    _one_line(exc, str(path), message)


def test_a_pickled_normalisation_needs_trust(tmp_path):
    marker = tmp_path / "marker"
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(UnsafeModelError) as exc:
        load_pickled_normalisation(evil, DummyVecEnv([_Tiny]))
    _one_line(exc, str(evil), "is a pickle, which runs code when loaded", "--trust-pickle")
    assert not marker.exists()
    genuine = tmp_path / "vecnormalize.pkl"
    _normalised(3).save(str(genuine))
    loaded = load_pickled_normalisation(genuine, DummyVecEnv([_Tiny, _Tiny]), trust_pickle=True)
    assert loaded.clip_obs == 7.0
    with pytest.raises(UnsafeModelError, match=r"replay buffer.*is a pickle"):
        load_pickled_replay_buffer(None, evil)
    assert not marker.exists()


def test_an_array_pickle_builds_arrays_and_nothing_else(tmp_path):
    good = tmp_path / "good.pkl"
    weights = {"a.weight": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.float32(2)}
    for protocol in (2, 5):
        good.write_bytes(pickle.dumps(weights, protocol=protocol))
        loaded = load_array_pickle(good)
        np.testing.assert_array_equal(loaded["a.weight"], weights["a.weight"])
    marker = tmp_path / "marker"
    for payload in ({"w": Payload(marker)}, [np.zeros(2), Payload(marker)]):
        evil = tmp_path / "evil.pkl"
        evil.write_bytes(pickle.dumps(payload))
        with pytest.raises(UnsafeModelError) as exc:
            load_array_pickle(evil)
        _one_line(exc, str(evil), "not a pickle of plain weights", "asks for io.open")
    assert not marker.exists()
    objects = tmp_path / "objects.pkl"
    objects.write_bytes(pickle.dumps({"w": np.array([1, "x"], dtype=object)}))
    with pytest.raises(UnsafeModelError, match="dtype object, not numbers"):
        load_array_pickle(objects)
