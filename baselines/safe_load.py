"""Loading what someone else saved without running any of it.

A pickle runs code when it is loaded: whoever wrote the file chooses which functions are
called. So vform never unpickles a file it is given unless the user says they trust it
(``--trust-pickle``); what it needs from such files it reads from data:

* **SB3 models** (:func:`load_sb3`). A ``model.zip`` holds a JSON ``data`` member whose
  values SB3 could not write as JSON are cloudpickles (``":serialized:"``: the spaces, the
  policy class, schedules, the last observation, ...), and ``.pth`` members that SB3 (2.9)
  reads with ``torch.load(weights_only=True)``. :func:`load_sb3` reads the archive once into
  memory, proves every ``.pth`` member plain weights with torch's restricted unpickler, and
  replaces every ``":serialized:"`` entry through SB3's ``custom_objects`` with what vform
  knows (the algorithm's ``MlpPolicy`` class, the spaces rebuilt from the entry's readable
  fields or given by the caller, constant schedules read from their text, ``None`` for the
  state SB3 rebuilds), so SB3 unpickles nothing; an entry it cannot replace is refused
  (:class:`UnsafeModelError`, one line naming the file and the entry).
* **VecNormalize statistics** (:func:`save_normalisation`, :func:`load_normalisation`):
  JSON; a legacy ``.pkl`` (``VecNormalize.save``) only with ``trust_pickle``
  (:func:`load_pickled_normalisation`); SB3's replay buffers likewise
  (:func:`load_pickled_replay_buffer`).
* **Weights pickled as numpy arrays** (an RLlib module's ``module_state.pkl``):
  :func:`load_array_pickle` unpickles with an allow-list of the few numpy and collections
  constructors such a file needs (what ``torch.load(weights_only=True)`` does for torch's),
  so a file that asks for anything else is refused before any of it runs.
"""

from __future__ import annotations

import codecs
import collections
import io
import json
import math
import os
import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecNormalize

from vform_io.paths import write_text_atomically

__all__ = [
    "MAX_MODEL_BYTES",
    "NORMALISATION_FORMAT",
    "PICKLE_RISK",
    "UnsafeModelError",
    "load_array_pickle",
    "load_normalisation",
    "load_pickled_normalisation",
    "load_pickled_replay_buffer",
    "load_sb3",
    "pickle_refusal",
    "read_regular_file",
    "save_normalisation",
]

MAX_MODEL_BYTES = 4 * 2**30
"""The largest model or weights file read (a policy of vform's is a few MB)."""
_MAX_DATA_BYTES = 64 * 2**20  # SB3's JSON `data` member: a few kB
_MAX_STATISTICS_BYTES = 256 * 2**20
NORMALISATION_FORMAT = 1
PICKLE_RISK = "which runs code when loaded; pass --trust-pickle only for a file you made or trust"
_SERIALIZED = ":serialized:"
# Entries SB3 rebuilds itself when they are None: the last observation and episode starts
# (reset before learning), the episode statistics (new deques), the buffer class (the
# default for the space), the learning-rate schedule (from `learning_rate`).
_REBUILT = frozenset(
    {
        "_last_obs",
        "_last_episode_starts",
        "_last_original_obs",
        "ep_info_buffer",
        "ep_success_buffer",
        "lr_schedule",
    }
)
_BUFFERS = ("rollout_buffer_class", "replay_buffer_class")
_BUFFER_MODULE = "stable_baselines3.common.buffers"
_SCHEDULES = ("clip_range", "clip_range_vf", "learning_rate")
_CONSTANT = re.compile(r"^ConstantSchedule\(val=([^()]+)\)$")
# Only used by learn(), never by predict(): a placeholder when the model is loaded to act.
_TRAINING_ONLY = {"train_freq": 1, "clip_range": 0.2, "clip_range_vf": None, "learning_rate": 0.0}
_BOX = "<class 'gymnasium.spaces.box.Box'>"
_DTYPES = frozenset({"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8"})


# What a pickle of numeric numpy arrays in (ordered) dicts needs, numpy 1 and 2 (resolved on
# use: numpy 2 warns on any touch of numpy.core).
def _core():
    return getattr(np, "_core", None) or np.core


_ARRAY_GLOBALS = {
    ("collections", "OrderedDict"): lambda: collections.OrderedDict,
    ("numpy", "dtype"): lambda: np.dtype,
    ("numpy", "ndarray"): lambda: np.ndarray,
    ("_codecs", "encode"): lambda: codecs.encode,  # bytes in protocol-2 pickles
    **{
        (f"numpy.{core}.{module}", name): (lambda m=module, n=name: getattr(getattr(_core(), m), n))
        for core in ("core", "_core")
        for module, name in (
            ("multiarray", "_reconstruct"),
            ("multiarray", "scalar"),
            ("numeric", "_frombuffer"),
        )
    },
}


class UnsafeModelError(ValueError):
    """A saved file vform refuses to load because loading it could run code (or it is
    damaged); one line naming the file and what is wrong."""


def pickle_refusal(path: str | os.PathLike, what: str = "") -> UnsafeModelError:
    """The refusal of the pickle ``path`` (``what``: which part of it) without
    ``--trust-pickle``."""
    where = f"{path}{f' ({what})' if what else ''}"
    return UnsafeModelError(f"{where} is a pickle, {PICKLE_RISK}")


def read_regular_file(path: str | os.PathLike, limit: int, what: str) -> bytes:
    """The bytes of the regular file ``path`` (at most ``limit``), read once: a FIFO or a
    device is refused before it is opened for reading, so nothing blocks or streams for
    ever.

    Raises:
        FileNotFoundError: No file at ``path``.
        UnsafeModelError: Not a regular file, or larger than ``limit``.
    """
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {path} not found") from None
    if not path.is_file():
        raise UnsafeModelError(f"{path}: not a regular file, so not a {what}")
    if info.st_size > limit:
        raise UnsafeModelError(f"{path}: {info.st_size:,} bytes, more than any {what} ({limit:,})")
    with path.open("rb") as handle:
        return handle.read(limit + 1)[: limit + 1]


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _numbers(text: Any, count: int) -> np.ndarray | None:
    """The ``count`` numbers numpy printed as ``text`` (``-1.0``, ``[-1. -1. -0.7853982]``),
    or ``None`` where it summarised them (``...``) or it is not such a print."""
    if not isinstance(text, str) or "..." in text:
        return None
    try:
        values = np.array(text.replace("[", " ").replace("]", " ").split(), dtype=np.float64)
    except ValueError:
        return None
    if len(values) == 1:
        return np.full(count, values[0])
    return values if len(values) == count else None


def _declared_space(item: Mapping, path: Path, key: str) -> tuple[tuple, str, tuple | None]:
    """``(shape, dtype, (low, high) or None)`` of a pickled Box, from the readable fields
    SB3 writes beside its pickle."""
    if item.get(":type:") != _BOX:
        raise UnsafeModelError(
            f"{path}: its {key} is a pickled {item.get(':type:')!s:.60}, not a Box vform knows"
        )
    shape, dtype = item.get("_shape"), item.get("dtype")
    if (
        not isinstance(shape, list)
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
        or dtype not in _DTYPES
    ):
        raise UnsafeModelError(f"{path}: its {key} does not declare a shape and dtype")
    count = math.prod(shape)
    # A Box writes one number for equal bounds (low_repr), its arrays otherwise.
    low = _numbers(item.get("low_repr"), count)
    high = _numbers(item.get("high_repr"), count)
    low = low if low is not None else _numbers(item.get("low"), count)
    high = high if high is not None else _numbers(item.get("high"), count)
    bounds = None if low is None or high is None else (low, high)
    return tuple(shape), dtype, bounds


def _same_bounds(ours: np.ndarray, theirs: np.ndarray) -> bool:
    ours = np.asarray(ours, dtype=np.float64).ravel()
    if ours.shape != theirs.shape or not np.array_equal(np.isinf(ours), np.isinf(theirs)):
        return False
    finite = np.isfinite(ours)
    # numpy prints float32 bounds with 8 digits: equal to float32 precision.
    return bool(np.allclose(ours[finite], theirs[finite], rtol=1e-6, atol=1e-7))


def _space(item: Mapping, path: Path, key: str, given: spaces.Space | None) -> spaces.Space:
    """The space to use for the pickled ``key``: ``given`` (checked against what the file
    declares), else a Box rebuilt from the declaration."""
    shape, dtype, bounds = _declared_space(item, path, key)
    what = key.replace("_", " ")
    if given is not None:
        if not isinstance(given, spaces.Box):
            raise UnsafeModelError(f"{path}: the {what} given is not a Box")
        if given.shape != shape or str(given.dtype) != dtype:
            raise UnsafeModelError(
                f"{path}: its {what} is a Box of shape {shape} ({dtype}), the one given has "
                f"shape {given.shape} ({given.dtype})"
            )
        if bounds is not None and not (
            _same_bounds(given.low, bounds[0]) and _same_bounds(given.high, bounds[1])
        ):
            raise UnsafeModelError(
                f"{path}: its {what} has other bounds than the one given "
                f"({item.get('low_repr')!s:.40} to {item.get('high_repr')!s:.40})"
            )
        return given
    if bounds is None:
        raise UnsafeModelError(
            f"{path}: its {what} does not say its bounds in readable form; give the space"
        )
    low, high = (b.reshape(shape).astype(dtype) for b in bounds)
    return spaces.Box(low, high, shape, dtype=np.dtype(dtype))


def _constant(item: Mapping) -> float | None:
    """The value of a pickled constant schedule, from its readable text, or ``None``."""
    text = item.get("value_schedule")
    match = _CONSTANT.match(text) if isinstance(text, str) else None
    if match is None:
        return None
    try:
        value = float(match[1])
    except ValueError:
        return None
    return value if math.isfinite(value) and value > 0 else None


def _replacement(
    cls, key: str, item: Mapping, path: Path, given: Mapping, for_training: bool
) -> Any:
    """What replaces the pickled data entry ``key``, or raises :class:`UnsafeModelError`."""
    if key in ("observation_space", "action_space"):
        return _space(item, path, key, given.get(key))
    if key == "policy_class":
        ours = cls.policy_aliases["MlpPolicy"]
        if item.get("__module__") != ours.__module__:
            raise UnsafeModelError(
                f"{path}: its policy class is from {item.get('__module__')!s:.60}, not "
                f"{cls.__name__}'s MlpPolicy ({ours.__module__})"
            )
        return ours
    if key in _BUFFERS:
        if item.get("__module__") != _BUFFER_MODULE:
            raise UnsafeModelError(f"{path}: its {key} is not one of SB3's buffers")
        return None
    if key in _REBUILT:
        return None
    if key in _SCHEDULES:
        value = _constant(item)
        if value is not None:
            return value
    if key in _TRAINING_ONLY and not for_training:
        return _TRAINING_ONLY[key]
    raise UnsafeModelError(
        f"{path}: its data entry {key!r} is a pickle (cloudpickle), {PICKLE_RISK}; vform "
        "cannot rebuild it from data"
        + (f" (give {key} to resume training from it)" if key in _TRAINING_ONLY else "")
    )


def _check_weights(archive: zipfile.ZipFile, path: Path) -> None:
    """Proves every ``.pth`` member plain weights: torch's restricted unpickler refuses any
    other object before it is built, so SB3's own load of the same bytes builds only those."""
    for name in archive.namelist():
        if os.path.splitext(name)[1] != ".pth":
            continue
        try:
            with archive.open(name) as member:
                torch.load(io.BytesIO(member.read()), map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ...
            raise UnsafeModelError(
                f"{path}: {name} is not plain weights ({_first_line(exc)})"
            ) from None


def load_sb3(
    cls,
    path: str | os.PathLike,
    *,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    custom_objects: Mapping[str, Any] | None = None,
    for_training: bool = False,
    **kwargs,
):
    """``cls.load(path, **kwargs)`` (``cls``: SB3's ``PPO`` or ``SAC``) without unpickling
    anything in the file.

    Args:
        cls: The algorithm class.
        path: The ``.zip`` SB3 saved.
        observation_space, action_space: The spaces the model acts in; each is checked
            against the shape, dtype and bounds the file declares. ``None``: rebuilt from
            that declaration.
        custom_objects: Other pickled entries' values (they win over vform's own).
        for_training: The model will learn on (``--resume``): the entries only ``learn``
            uses (``train_freq``, a schedule that is not a constant) must be readable or
            given, not replaced by placeholders.
        kwargs: For ``cls.load`` (``env``, ``device``, ``tensorboard_log``, ...).

    Raises:
        FileNotFoundError: No file at ``path``.
        UnsafeModelError: (a ``ValueError``) Not a regular file, not a zip archive, a
            damaged one, a ``.pth`` member that is not plain weights, a pickled entry vform
            cannot replace, or spaces that differ from those given; one line.
    """
    path = Path(path)
    blob = read_regular_file(path, MAX_MODEL_BYTES, f"{cls.__name__} model")
    try:
        archive = zipfile.ZipFile(io.BytesIO(blob))
    except zipfile.BadZipFile:
        raise UnsafeModelError(f"{path}: not a zip archive, so not an SB3 model") from None
    with archive:
        try:
            damaged = archive.testzip()
            info = archive.getinfo("data")
        except KeyError:
            raise UnsafeModelError(f"{path}: no data member, so not an SB3 model") from None
        except Exception as exc:  # zlib.error, BadZipFile, EOFError, NotImplementedError
            raise UnsafeModelError(f"{path}: a damaged zip archive ({_first_line(exc)})") from None
        if damaged is not None:
            raise UnsafeModelError(f"{path}: {damaged} is damaged (its CRC does not match)")
        if info.file_size > _MAX_DATA_BYTES:
            raise UnsafeModelError(f"{path}: its data member is {info.file_size:,} bytes")
        try:
            data = json.loads(archive.read("data").decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise UnsafeModelError(f"{path}: its data is not JSON ({_first_line(exc)})") from None
        if not isinstance(data, dict):
            raise UnsafeModelError(f"{path}: its data is not a JSON object")
        _check_weights(archive, path)
    given = {"observation_space": observation_space, "action_space": action_space}
    replace = dict(custom_objects or {})
    for key, item in data.items():
        if key not in replace and isinstance(item, dict) and _SERIALIZED in item:
            replace[key] = _replacement(cls, key, item, path, given, for_training)
    for key, space in given.items():
        if space is not None and key not in replace:
            replace[key] = space  # a model whose spaces were JSON (none of SB3's are)
    # The bytes checked above, not the file again: it may have changed since.
    return cls.load(io.BytesIO(blob), custom_objects=replace, **kwargs)


class _ArrayUnpickler(pickle.Unpickler):
    """Builds only dicts, lists, tuples, numbers, strings and numpy arrays."""

    def find_class(self, module: str, name: str):
        resolve = _ARRAY_GLOBALS.get((module, name))
        if resolve is None:
            raise pickle.UnpicklingError(f"it asks for {module}.{name}")
        return resolve()

    def persistent_load(self, pid):
        raise pickle.UnpicklingError("it refers to objects outside the file")


def _only_arrays(value: Any, path: Path) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise UnsafeModelError(f"{path}: a key of type {type(key).__name__}")
            _only_arrays(item, path)
    elif isinstance(value, list | tuple):
        for item in value:
            _only_arrays(item, path)
    elif isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise UnsafeModelError(f"{path}: an array of dtype {value.dtype}, not numbers")
    elif not isinstance(value, int | float | str | bool | np.generic) and value is not None:
        raise UnsafeModelError(f"{path}: holds a {type(value).__name__}, not numbers")


def load_array_pickle(path: str | os.PathLike, limit: int = MAX_MODEL_BYTES) -> Any:
    """The content of a pickle of numeric numpy arrays in dicts and lists (model weights),
    unpickled with an allow-list: a file that asks for any other constructor is refused
    before anything of it runs.

    Raises:
        FileNotFoundError: No file at ``path``.
        UnsafeModelError: Not a regular file, too large, or it holds anything but numbers.
    """
    path = Path(path)
    blob = read_regular_file(path, limit, "weights file")
    try:
        value = _ArrayUnpickler(io.BytesIO(blob)).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
        raise UnsafeModelError(
            f"{path}: not a pickle of plain weights ({_first_line(exc)}); it may run code "
            "when loaded: pass --trust-pickle only for a file you made or trust"
        ) from None
    except RecursionError:
        raise UnsafeModelError(f"{path}: nested too deeply for a weights file") from None
    _only_arrays(value, path)
    return value


def _rms_dict(rms) -> dict:
    return {"mean": rms.mean.tolist(), "var": rms.var.tolist(), "count": float(rms.count)}


def save_normalisation(vecnormalize: VecNormalize, path: str | os.PathLike) -> Path:
    """Writes ``vecnormalize``'s statistics and settings to the JSON file ``path``
    (atomically: a hidden temporary renamed over it; a symbolic link is refused).

    Raises:
        ValueError: A statistic is NaN or infinite (JSON holds finite numbers only).
        OutputFolderError: ``path`` is a symbolic link or not a regular file.
    """
    obs = getattr(vecnormalize, "obs_rms", None)
    content = {
        "vform_normalisation": NORMALISATION_FORMAT,
        "training": bool(vecnormalize.training),
        "norm_obs": bool(vecnormalize.norm_obs),
        "norm_reward": bool(vecnormalize.norm_reward),
        "norm_obs_keys": vecnormalize.norm_obs_keys,
        "clip_obs": float(vecnormalize.clip_obs),
        "clip_reward": float(vecnormalize.clip_reward),
        "gamma": float(vecnormalize.gamma),
        "epsilon": float(vecnormalize.epsilon),
        "obs_rms": (
            None
            if obs is None
            else {k: _rms_dict(v) for k, v in obs.items()}
            if isinstance(obs, dict)
            else _rms_dict(obs)
        ),
        "ret_rms": _rms_dict(vecnormalize.ret_rms),
    }
    try:
        text = json.dumps(content, indent=1, allow_nan=False) + "\n"
    except ValueError:
        raise ValueError(f"{path}: the normalisation statistics are not finite") from None
    return write_text_atomically(path, text)


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _set_rms(rms, saved: Any, path: Path, what: str) -> None:
    if not isinstance(saved, dict) or set(saved) != {"mean", "var", "count"}:
        raise ValueError(f"{path}: {what} must hold mean, var and count")
    try:
        mean = np.array(saved["mean"], dtype=np.float64)
        var = np.array(saved["var"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {what} mean and var must be numbers") from None
    if mean.shape != rms.mean.shape or var.shape != rms.var.shape:
        raise ValueError(
            f"{path}: {what} has shape {mean.shape}, the env's observations {rms.mean.shape}"
        )
    if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all()):
        raise ValueError(f"{path}: {what} must be finite, its var >= 0")
    if not _finite(saved["count"]) or saved["count"] <= 0:
        raise ValueError(f"{path}: {what} count must be a number > 0")
    rms.mean, rms.var, rms.count = mean, var, float(saved["count"])


def load_normalisation(path: str | os.PathLike, venv) -> VecNormalize:
    """A ``VecNormalize`` around ``venv`` with the statistics and settings that
    :func:`save_normalisation` wrote to ``path``.

    Raises:
        FileNotFoundError: No file at ``path``.
        ValueError: Not such a file, a setting or statistic of the wrong type or shape (one
            line naming the file and the field).
    """
    path = Path(path)
    blob = read_regular_file(path, _MAX_STATISTICS_BYTES, "normalisation file")
    try:
        saved = json.loads(blob.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ValueError(f"{path}: not JSON ({_first_line(exc)})") from None
    if not isinstance(saved, dict) or saved.get("vform_normalisation") != NORMALISATION_FORMAT:
        raise ValueError(f"{path}: not a normalisation file of vform's")
    for key in ("training", "norm_obs", "norm_reward"):
        if not isinstance(saved.get(key), bool):
            raise ValueError(f"{path}: {key} must be true or false, got {saved.get(key)!r:.40}")
    for key in ("clip_obs", "clip_reward", "gamma", "epsilon"):
        if not _finite(saved.get(key)) or saved[key] <= 0:
            raise ValueError(f"{path}: {key} must be a number > 0, got {saved.get(key)!r:.40}")
    keys = saved.get("norm_obs_keys")
    if keys is not None and not (isinstance(keys, list) and all(isinstance(k, str) for k in keys)):
        raise ValueError(f"{path}: norm_obs_keys must be null or a list of names")
    try:
        wrapper = VecNormalize(
            venv,
            training=saved["training"],
            norm_obs=saved["norm_obs"],
            norm_reward=saved["norm_reward"],
            clip_obs=float(saved["clip_obs"]),
            clip_reward=float(saved["clip_reward"]),
            gamma=float(saved["gamma"]),
            epsilon=float(saved["epsilon"]),
            norm_obs_keys=keys,
        )
    except (AssertionError, ValueError, KeyError) as exc:
        raise ValueError(f"{path}: does not fit this env ({_first_line(exc)})") from None
    if saved["norm_obs"]:
        obs = wrapper.obs_rms
        if isinstance(obs, dict):
            stored = saved.get("obs_rms")
            if not isinstance(stored, dict) or set(stored) != set(obs):
                raise ValueError(f"{path}: obs_rms must hold the keys {sorted(obs)}")
            for key, rms in obs.items():
                _set_rms(rms, stored[key], path, f"obs_rms[{key!r}]")
        else:
            _set_rms(obs, saved.get("obs_rms"), path, "obs_rms")
    _set_rms(wrapper.ret_rms, saved.get("ret_rms"), path, "ret_rms")
    return wrapper


def load_pickled_normalisation(
    path: str | os.PathLike, venv, trust_pickle: bool = False
) -> VecNormalize:
    """``VecNormalize.load(path, venv)`` of a legacy ``.pkl``, only with ``trust_pickle``
    (convert it once with :func:`save_normalisation`).

    Raises:
        UnsafeModelError: ``trust_pickle`` is False (the message names the risk).
        FileNotFoundError: No file at ``path``.
    """
    path = Path(path)
    if not trust_pickle:
        raise pickle_refusal(path, "VecNormalize statistics")
    read_regular_file(path, _MAX_STATISTICS_BYTES, "normalisation file")
    return VecNormalize.load(str(path), venv)


def load_pickled_replay_buffer(model, path: str | os.PathLike, trust_pickle: bool = False) -> None:
    """``model.load_replay_buffer(path)`` (SB3 pickles replay buffers), only with
    ``trust_pickle``.

    Raises:
        UnsafeModelError: ``trust_pickle`` is False (the message names the risk).
    """
    if not trust_pickle:
        raise pickle_refusal(path, "a replay buffer")
    model.load_replay_buffer(str(path))
