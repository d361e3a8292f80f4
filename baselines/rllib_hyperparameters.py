"""Hyperparameters of ``vform train --backend rllib``: the defaults, and the checks that turn
a bad ``--hp`` into one line naming the key and the value before Ray starts.

A key is one of RLlib's own names for the algorithm (the arguments of its config's
``training()``, e.g. ``lr``, ``gamma``, ``lambda_``, ``train_batch_size_per_learner``,
``minibatch_size``, ``num_epochs``, ``clip_param``, SAC's ``actor_lr``), or a field of the
default network (:class:`ray.rllib.core.rl_module.default_model_config.DefaultModelConfig`,
e.g. ``fcnet_hiddens``). :data:`RULES` checks the type and range of the common ones;
:func:`check_hyperparameters` then builds the config and runs RLlib's own
``validate()``, which needs no running Ray, so that nothing fails after the cluster started.
Batch sizes count *agent* transitions (``count_steps_by="agent_steps"``), like ``--timesteps``
and the SB3 path.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.algorithms.appo import APPOConfig
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.algorithms.sac import SACConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

__all__ = [
    "ALGORITHMS",
    "MODEL_KEYS",
    "RULES",
    "check_hyperparameters",
    "default_hyperparameters",
    "known_keys",
    "split",
]

ALGORITHMS: dict[str, type[AlgorithmConfig]] = {
    "ppo": PPOConfig,
    "appo": APPOConfig,
    "sac": SACConfig,
}

MODEL_KEYS = frozenset(f.name for f in dataclasses.fields(DefaultModelConfig))
"""``--hp`` keys that go to the RLModule's ``model_config`` rather than to ``training()``."""

# training() arguments that are the old API stack's, classes rather than values, or that
# vform sets itself: the RLlibPolicy unsquashes actions exactly as training did, so the
# action post-processing must stay RLlib's default (normalize, no clip).
_REFUSED = frozenset(
    {
        "model",
        "optimizer",
        "train_batch_size",
        "num_sgd_iter",
        "learner_class",
        "learner_connector",
        "learner_config_dict",
        "add_default_connectors_to_learner_pipeline",
        "q_model_config",
        "policy_model_config",
        "optimization_config",
        "clip_actions",
        "_deterministic_loss",
        "_use_beta_distribution",
    }
)


def default_hyperparameters(algo: str) -> dict[str, Any]:
    """The defaults of :func:`baselines.rllib.train_rllib`: small nets for CPU training
    on 44-float observations, the SB3 path's sizes where the algorithm has them.

    PPO's ``vf_clip_param`` is raised from RLlib's 10: it clips the *value loss*, and the
    env's raw returns (hundreds to thousands over a 500-step episode; RLlib has no reward
    normalisation of SB3's ``VecNormalize`` kind) would otherwise zero its gradient.
    SAC keeps its replay buffer multi-agent (one buffer of the shared module's transitions).
    """
    net = {"fcnet_hiddens": [64, 64]}
    if algo == "ppo":
        return {
            "lr": 1e-3,
            "gamma": 0.99,
            "lambda_": 0.95,
            "clip_param": 0.2,
            "vf_clip_param": 1e8,
            "entropy_coeff": 0.0,
            "num_epochs": 10,
            "minibatch_size": 256,
            "train_batch_size_per_learner": 2560,
            **net,
        }
    if algo == "appo":
        return {
            "lr": 5e-4,
            "gamma": 0.99,
            "lambda_": 0.95,
            "clip_param": 0.4,
            "entropy_coeff": 0.0,
            "train_batch_size_per_learner": 500,
            **net,
        }
    if algo == "sac":
        return {
            "actor_lr": 3e-4,
            "critic_lr": 3e-4,
            "alpha_lr": 3e-4,
            "gamma": 0.99,
            "tau": 0.005,
            "train_batch_size_per_learner": 256,
            "num_steps_sampled_before_learning_starts": 2000,
            "replay_buffer_config": {"type": "MultiAgentEpisodeReplayBuffer", "capacity": 200_000},
            **net,
        }
    raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGORITHMS)}")


def _real(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _in(low: float, high: float = math.inf, *, open_low: bool = False) -> Callable[[Any], bool]:
    return lambda v: _real(v) and (v > low if open_low else v >= low) and v <= high


def _whole(low: int) -> Callable[[Any], bool]:
    return lambda v: _real(v) and float(v).is_integer() and v >= low


def _widths(v: Any) -> bool:
    return isinstance(v, list | tuple) and all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in v
    )


_POSITIVE = ("a number > 0", _in(0, open_low=True))
_NON_NEGATIVE = ("a number >= 0", _in(0))
_ACTIVATIONS = ("tanh", "relu", "swish", "silu", "elu", "linear")
RULES: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "lr": _POSITIVE,
    "actor_lr": _POSITIVE,
    "critic_lr": _POSITIVE,
    "alpha_lr": _POSITIVE,
    "gamma": ("a number in (0, 1]", _in(0, 1, open_low=True)),
    "lambda_": ("a number in [0, 1]", _in(0, 1)),
    "tau": ("a number in (0, 1]", _in(0, 1, open_low=True)),
    "clip_param": _POSITIVE,
    "vf_clip_param": _POSITIVE,
    "entropy_coeff": _NON_NEGATIVE,
    "vf_loss_coeff": _NON_NEGATIVE,
    "kl_coeff": _NON_NEGATIVE,
    "grad_clip": ("null or a number > 0", lambda v: v is None or _in(0, open_low=True)(v)),
    "num_epochs": ("a whole number >= 1", _whole(1)),
    "minibatch_size": ("a whole number >= 1", _whole(1)),
    "train_batch_size_per_learner": ("a whole number >= 1", _whole(1)),
    "num_steps_sampled_before_learning_starts": ("a whole number >= 0", _whole(0)),
    "n_step": ("a whole number >= 1", _whole(1)),
    "replay_buffer_config": ("an object with a 'type'", lambda v: isinstance(v, dict)),
    "fcnet_hiddens": ("a list of layer widths >= 1", _widths),
    "head_fcnet_hiddens": ("a list of layer widths >= 1", _widths),
    "fcnet_activation": (f"one of {', '.join(_ACTIVATIONS)}", lambda v: v in _ACTIVATIONS),
    "free_log_std": ("true or false", lambda v: isinstance(v, bool)),
    "vf_share_layers": ("true or false", lambda v: isinstance(v, bool)),
}


def known_keys(algo: str) -> list[str]:
    """Every ``--hp`` key ``algo`` takes: its config's ``training()`` arguments (the
    algorithm's and the base class's), less :data:`_REFUSED`, and :data:`MODEL_KEYS`."""
    names = set(MODEL_KEYS)
    for cls in {ALGORITHMS[algo], AlgorithmConfig}:
        names.update(p for p in inspect.signature(cls.training).parameters if p != "self")
    return sorted(names - _REFUSED - {"kwargs"})


def split(params: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(training, model_config)``: the hyperparameters for ``training()`` and those for the
    RLModule's network."""
    training = {k: v for k, v in params.items() if k not in MODEL_KEYS}
    return training, {k: v for k, v in params.items() if k in MODEL_KEYS}


def check_hyperparameters(algo: str, given: dict[str, Any]) -> dict[str, Any]:
    """``given`` checked for ``algo``, returned as a new dict.

    Raises:
        ValueError: An unknown algorithm or key, a value of the wrong type or range, a PPO
            minibatch larger than its train batch, or a config that RLlib's ``validate()``
            refuses (one line, naming the key where RLlib does).
    """
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGORITHMS)}")
    known = known_keys(algo)
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ValueError(
            f"unknown {algo} hyperparameter(s) {', '.join(unknown)} for the rllib backend; "
            f"choose from {', '.join(known)}"
        )
    for key, value in given.items():
        if key in RULES and not RULES[key][1](value):
            raise ValueError(f"hyperparameter {key} must be {RULES[key][0]}, got {value!r}")
    params = default_hyperparameters(algo) | given
    if algo == "ppo" and params["minibatch_size"] > params["train_batch_size_per_learner"]:
        raise ValueError(
            f"minibatch_size {params['minibatch_size']} exceeds train_batch_size_per_learner "
            f"{params['train_batch_size_per_learner']}: a minibatch is cut from one batch"
        )
    training, model = split(params)
    try:
        ALGORITHMS[algo]().training(**training).rl_module(model_config=model).validate()
    except (TypeError, ValueError, AssertionError) as exc:
        raise ValueError(f"bad {algo} hyperparameters {sorted(given)}: {exc}") from None
    return dict(given)
