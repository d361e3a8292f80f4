"""Hyperparameters of ``vform train``: the defaults, and the checks that turn a bad
``--hp`` into one line naming the key and the value before any training starts.

:func:`check_hyperparameters` checks every key against what the SB3 algorithm accepts
(its constructor's arguments, less those :func:`baselines.train.train` sets itself) and
every value against :data:`HYPERPARAMETER_RULES` (type and range: sizes >= 1, a learning
rate > 0, ``gamma`` in (0, 1], ...), so that nothing fails later inside SB3 or, worse,
trains on a string. :func:`check_rollout` is PPO's cross-check (a minibatch no larger than
a rollout), :func:`check_resume_hyperparameters` the rule for ``--resume``: the
checkpoint's hyperparameters are kept, and an ``--hp`` that differs from them is an error
(re-stating the same value is fine).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from baselines.sb3 import ALGORITHMS, IMITATION_ALGOS

MAPPO = "mappo"
"""MAPPO (:mod:`baselines.mappo`): trained by vform's own loop on TorchRL, not an SB3 class."""
# Every algorithm `vform train` knows, and those whose settings are their defaults' keys.
KNOWN_ALGOS = (*ALGORITHMS, MAPPO)
_OWN_LOOP = (*IMITATION_ALGOS, MAPPO)

__all__ = [
    "HYPERPARAMETER_RULES",
    "KNOWN_ALGOS",
    "MAPPO",
    "check_hyperparameters",
    "check_resume_hyperparameters",
    "check_rollout",
    "default_hyperparameters",
    "fit_batch",
]


def default_hyperparameters(algo: str) -> dict[str, Any]:
    """The defaults of :func:`baselines.train.train` (small nets: CPU training, 45-float
    observations).

    PPO: large rollouts of short per-slot length (64 steps of every robot of every sub-env),
    minibatches of 4096 and 4 epochs, so that the update keeps pace with the vector env on
    two cores (:func:`baselines.train.train`'s 64 sub-envs: over 20,000 robot transitions a
    second); ``[64, 64]`` nets (``[128, 128]`` learnt no better and cost 2.4x per update);
    a narrow initial exploration (``log_std_init=-1``, std 0.37 of the normalised action
    box) since a unit-std Gaussian mostly saturates the commands. ``batch_size`` is capped
    at one rollout when fewer sub-envs are given (:func:`check_rollout`).
    """
    if algo == "ppo":
        return {
            "n_steps": 64,
            "batch_size": 4096,
            "n_epochs": 4,
            "learning_rate": 3e-4,
            "gamma": 0.99,
            "gae_lambda": 0.95,
            "clip_range": 0.2,
            "ent_coef": 0.0,
            "policy_kwargs": {"net_arch": [64, 64], "log_std_init": -1.0},
        }
    if algo == "sac":
        return {
            "buffer_size": 200_000,
            "learning_starts": 2_000,
            "batch_size": 256,
            "learning_rate": 3e-4,
            "gamma": 0.99,
            "tau": 0.005,
            "train_freq": 1,
            "gradient_steps": 1,
            "policy_kwargs": {"net_arch": [64, 64]},
        }
    if algo in IMITATION_ALGOS:
        # The student is PPO's actor, so `vform train --algo ppo --init` starts from it
        # with PPO's defaults; MSE regression of its mean on the DMPC's commands with Adam.
        params = {
            "epochs": 10,
            "batch_size": 256,
            "learning_rate": 1e-3,
            "policy_kwargs": {"net_arch": [64, 64], "log_std_init": -1.0},
            # Std of the noise on the commands the DMPC applies while collecting, as a
            # fraction of the action bound (its labels stay clean; DART). On `standard`
            # (1M transitions, [64, 64]) 0.2 cut BC's contacts from 2.62 to 0.375 per
            # episode, all goals kept; 0 leaves the student blind to its own drift.
            "noise": 0.2,
        }
        if algo == "dagger":
            # Round 0 is the DMPC's (behaviour cloning's data); from round 1 the learner
            # drives alone (beta_i = beta_decay ** i, the probability of the DMPC's command).
            params |= {"rounds": 4, "beta_decay": 0.0}
        return params
    if algo == MAPPO:
        # PPO's defaults above, so that the two compare alike (the nets' settings as flat
        # keys: TorchRL takes no policy_kwargs), SB3's value and gradient-clip weights, and a
        # critic the size of the actor.
        params = default_hyperparameters("ppo")
        nets = params.pop("policy_kwargs")
        return params | {"vf_coef": 0.5, "max_grad_norm": 0.5, **nets, "critic_arch": [64, 64]}
    raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(KNOWN_ALGOS)}")


def _real(v: Any) -> bool:
    return (
        isinstance(v, int | float | np.integer | np.floating)
        and not isinstance(v, bool | np.bool_)
        and math.isfinite(v)
    )


def _whole(v: Any) -> bool:
    return _real(v) and float(v).is_integer()


def _in(low: float, high: float = math.inf, *, open_low: bool = False) -> Callable[[Any], bool]:
    return lambda v: _real(v) and (v > low if open_low else v >= low) and v <= high


def _count(low: int, high: int | None = None) -> tuple[str, Callable[[Any], bool]]:
    if high is None:
        return f"a whole number >= {low}", lambda v: _whole(v) and v >= low
    return f"a whole number in [{low}, {high:.0e}]", lambda v: _whole(v) and low <= v <= high


# Sizes that allocate: a typo of a few orders of magnitude above these asks for more memory
# than a workstation has (a PPO rollout is n_steps x slots x obs floats; a SAC replay
# buffer buffer_size x 2 observations; a layer width^2 weights), so it is refused up front
# instead of failing deep inside numpy or torch.
_MAX_ROLLOUT_STEPS = 10**6
_MAX_BUFFER = 10**7
_MAX_WIDTH = 8192


def _net_arch(v: Any) -> bool:
    """A list of layer widths, or a dict of such lists (``pi``/``vf``, ``pi``/``qf``)."""
    if isinstance(v, dict):
        return all(_net_arch(layers) and not isinstance(layers, dict) for layers in v.values())
    return isinstance(v, list | tuple) and all(
        _whole(n) and int(n) == n and 1 <= n <= _MAX_WIDTH for n in v
    )


def _policy_kwargs(v: Any) -> bool:
    return v is None or (isinstance(v, dict) and _net_arch(v.get("net_arch", [])))


def _train_freq(v: Any) -> bool:
    if isinstance(v, list | tuple):
        return len(v) == 2 and _whole(v[0]) and v[0] >= 1 and v[1] in ("step", "episode")
    return _whole(v) and v >= 1


def _sac_ent_coef(v: Any) -> bool:
    if not isinstance(v, str):
        return _real(v) and v >= 0
    head, _, tail = v.partition("_")
    try:
        return head == "auto" and (not tail or 0 < float(tail) < math.inf)
    except ValueError:
        return False


def _is_object(v: Any) -> bool:
    # What a command line can spell (numbers, strings, lists, dicts) is never one.
    return not isinstance(v, int | float | complex | str | list | tuple | dict | np.generic)


_BOOL = ("true or false", lambda v: isinstance(v, bool | np.bool_))
_SCHEDULE = ("a number > 0 (or a schedule)", lambda v: callable(v) or _in(0, open_low=True)(v))
_KWARGS = ("a dict or null", lambda v: v is None or isinstance(v, dict))
# Python objects: an API caller may pass them, a command line cannot.
_SCHEDULES = ("learning_rate", "clip_range", "clip_range_vf")
_OBJECT = ("a Python object (not settable from the command line)", _is_object)
_COMMON = {
    "learning_rate": _SCHEDULE,
    "gamma": ("a number in (0, 1]", _in(0, 1, open_low=True)),
    "batch_size": _count(1, _MAX_BUFFER),
    "use_sde": _BOOL,
    "sde_sample_freq": _count(-1),
    "stats_window_size": _count(1),
    "policy_kwargs": (
        f"a dict whose net_arch lists whole numbers in [1, {_MAX_WIDTH}]",
        _policy_kwargs,
    ),
}
# What is known to break SB3 (or to make no sense) per key; a key SB3 accepts that is not
# listed here goes through unchecked.
HYPERPARAMETER_RULES: dict[str, dict[str, tuple[str, Callable[[Any], bool]]]] = {
    "ppo": _COMMON
    | {
        "n_steps": _count(1, _MAX_ROLLOUT_STEPS),
        # SB3 asserts it: advantages are normalised per minibatch.
        "batch_size": _count(2, _MAX_BUFFER),
        "n_epochs": _count(1),
        "gae_lambda": ("a number in [0, 1]", _in(0, 1)),
        "clip_range": _SCHEDULE,
        "clip_range_vf": ("null or " + _SCHEDULE[0], lambda v: v is None or _SCHEDULE[1](v)),
        "normalize_advantage": _BOOL,
        "ent_coef": ("a number >= 0", _in(0)),
        "vf_coef": ("a number >= 0", _in(0)),
        "max_grad_norm": ("a number > 0", _in(0, open_low=True)),
        "target_kl": ("null or a number > 0", lambda v: v is None or _in(0, open_low=True)(v)),
        "rollout_buffer_class": _OBJECT,
        "rollout_buffer_kwargs": _KWARGS,
    },
    "sac": _COMMON
    | {
        "buffer_size": _count(1, _MAX_BUFFER),
        "learning_starts": _count(0),
        "tau": ("a number in (0, 1]", _in(0, 1, open_low=True)),
        "train_freq": ("a whole number >= 1 or [n, 'step' | 'episode']", _train_freq),
        "gradient_steps": (
            "a whole number >= 1, or -1",
            lambda v: _whole(v) and (v >= 1 or v == -1),
        ),
        "n_steps": _count(1, _MAX_ROLLOUT_STEPS),
        "ent_coef": ("'auto', 'auto_X' (X > 0) or a number >= 0", _sac_ent_coef),
        "target_update_interval": _count(1),
        "target_entropy": ("'auto' or a number", lambda v: v == "auto" or _real(v)),
        "use_sde_at_warmup": _BOOL,
        "optimize_memory_usage": _BOOL,
        "action_noise": _OBJECT,
        "replay_buffer_class": _OBJECT,
        "replay_buffer_kwargs": _KWARGS,
    },
}
_IMITATION = {
    "epochs": ("a whole number in [1, 10000]", lambda v: _whole(v) and 1 <= v <= 10_000),
    "batch_size": _count(1, _MAX_BUFFER),
    "learning_rate": ("a number > 0", _in(0, open_low=True)),
    "policy_kwargs": _COMMON["policy_kwargs"],
    "noise": ("a number in [0, 1]", _in(0, 1)),
}
_ARCH = (
    f"a list of whole numbers in [1, {_MAX_WIDTH}]",
    lambda v: isinstance(v, list | tuple) and bool(v) and _net_arch(v),
)
HYPERPARAMETER_RULES[MAPPO] = {
    "n_steps": _count(1, _MAX_ROLLOUT_STEPS),
    "batch_size": _count(2, _MAX_BUFFER),
    "n_epochs": _count(1),
    "learning_rate": ("a number > 0", _in(0, open_low=True)),
    "gamma": ("a number in (0, 1]", _in(0, 1, open_low=True)),
    "gae_lambda": ("a number in [0, 1]", _in(0, 1)),
    "clip_range": ("a number > 0", _in(0, open_low=True)),
    "ent_coef": ("a number >= 0", _in(0)),
    "vf_coef": ("a number >= 0", _in(0)),
    "max_grad_norm": ("a number > 0", _in(0, open_low=True)),
    "net_arch": _ARCH,
    "critic_arch": _ARCH,
    "log_std_init": ("a number in [-20, 2]", _in(-20, 2)),
}
HYPERPARAMETER_RULES["bc"] = dict(_IMITATION)
HYPERPARAMETER_RULES["dagger"] = _IMITATION | {
    "rounds": ("a whole number in [1, 1000]", lambda v: _whole(v) and 1 <= v <= 1000),
    "beta_decay": ("a number in [0, 1]", _in(0, 1)),
}
# Constructor arguments train() sets itself, and where they come from.
_SET_BY_TRAIN = {
    "policy": "train always uses MlpPolicy",
    "env": "train builds it from the scenario or suite",
    "seed": "train sets it from its seed, --seed",
    "device": "train runs on the CPU",
    "tensorboard_log": "train logs to OUT/tb",
    "verbose": "train sets it from its verbose argument",
    "_init_setup_model": "internal to SB3",
}


def _plain(value: Any, whole: bool) -> Any:
    """Numpy scalars as Python ones, and a whole number as an int (``--hp n_steps=2e3``
    reads as the float 2000.0, which SB3 cannot size a buffer with)."""
    if isinstance(value, np.generic):
        value = value.item()
    return int(value) if whole and isinstance(value, float) else value


def check_hyperparameters(algo: str, hyperparameters: dict) -> dict:
    """``hyperparameters`` checked key by key for ``algo`` and normalised (integer-valued
    floats to ints, ``train_freq`` to a tuple).

    Raises:
        ValueError: A key the algorithm has no use for, one :func:`train` sets itself, or a
            value of the wrong type or range; the message names the key and the value.
    """
    if algo not in KNOWN_ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(KNOWN_ALGOS)}")
    if algo in _OWN_LOOP:  # vform's own training loop's settings, not an SB3 class's
        accepted = set(default_hyperparameters(algo))
    else:
        accepted = set(inspect.signature(ALGORITHMS[algo].__init__).parameters) - {"self"}
    rules = HYPERPARAMETER_RULES[algo]
    checked = {}
    for key, value in hyperparameters.items():
        where = f"bad {algo} hyperparameters: {key}={value!r}"
        if not isinstance(key, str):
            raise ValueError(f"bad {algo} hyperparameters: key {key!r} is not a string")
        if key in _SET_BY_TRAIN:
            raise ValueError(f"{where}: not a hyperparameter ({_SET_BY_TRAIN[key]})")
        if key not in accepted:
            others = [a for a in KNOWN_ALGOS if a != algo and key in HYPERPARAMETER_RULES[a]]
            hint = f" (a {others[0]} hyperparameter)" if others else ""
            valid = ", ".join(sorted(accepted - set(_SET_BY_TRAIN)))
            raise ValueError(f"{where}: unknown key for {algo}{hint}; valid keys: {valid}")
        requirement, ok = rules.get(key, ("", lambda v: True))
        if not ok(value):
            raise ValueError(f"{where}: must be {requirement}")
        value = _plain(value, requirement.startswith("a whole number"))
        if key == "train_freq" and isinstance(value, list | tuple):
            # SB3 takes a tuple only; a JSON list would be read as a frequency.
            value = (_plain(value[0], True), value[1])
        checked[key] = value
    return checked


def fit_batch(algo: str, params: dict, given: dict, slots: int) -> dict:
    """``params`` with PPO's (and MAPPO's) default ``batch_size`` cut to one rollout of
    ``slots`` slots when it is larger (a ``batch_size`` given is kept: :func:`check_rollout`
    judges it)."""
    if algo not in ("ppo", MAPPO) or "batch_size" in given:
        return params
    return {**params, "batch_size": min(params["batch_size"], params["n_steps"] * slots)}


def check_rollout(algo: str, params: dict, slots: int, n_envs: int) -> None:
    """PPO's (and MAPPO's) minibatches are cut from one rollout of ``n_steps`` per slot."""
    if algo not in ("ppo", MAPPO):
        return
    rollout = params["n_steps"] * slots
    if params["batch_size"] > rollout:
        raise ValueError(
            f"bad {algo} hyperparameters: batch_size={params['batch_size']} is larger than a "
            f"rollout (n_steps={params['n_steps']} x {slots} slots = {rollout}; the slots are "
            f"{n_envs} sub-env(s) x {slots // n_envs} robots)"
        )


def _setting(model, key: str) -> Any:
    """The value ``key`` had when ``model`` was built (SB3 turns some into schedules)."""
    value = getattr(model, key, None)
    if key == "train_freq" and hasattr(value, "frequency"):
        return (value.frequency, value.unit.value)
    if key in _SCHEDULES and callable(value):
        return value(1.0)
    return value


def _same(given: Any, current: Any) -> bool:
    if isinstance(given, dict) and isinstance(current, dict):
        return all(k in current and _same(v, current[k]) for k, v in given.items())
    if isinstance(given, list | tuple) and isinstance(current, list | tuple):
        return len(given) == len(current) and all(map(_same, given, current))
    if _real(given) and _real(current):
        return math.isclose(given, current, rel_tol=1e-9, abs_tol=0.0)
    return given == current


def check_resume_hyperparameters(model, given: dict, resume: Path) -> None:
    """``--resume`` keeps the checkpoint's hyperparameters: a different ``--hp`` is an
    error rather than a setting silently dropped (re-stating the same value is fine)."""
    conflicts = []
    for key, value in given.items():
        if key == "train_freq" and _whole(value):
            value = (value, "step")
        if key == "target_entropy" and value == "auto":
            value = -float(np.prod(model.action_space.shape))
        current = _setting(model, key)
        if not _same(value, current):
            conflicts.append(f"{key}={value!r} given, {current!r} in the checkpoint")
    if conflicts:
        raise ValueError(
            f"--resume keeps the hyperparameters of {resume}: "
            + "; ".join(conflicts)
            + " (drop those --hp, or train anew without --resume)"
        )
