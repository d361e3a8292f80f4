"""Where a trained model came from, and the check that it meets the env it is asked to drive.

A model trained by ``vform train`` has a ``train.json`` beside it (or, for a checkpoint in
``DIR/checkpoints/``, in ``DIR``) whose ``env_options`` are every
:class:`vform_env.EnvConfig` field of its training envs, as resolved (the scenario's robot
count, spacing, leader and noise filled in). :func:`load_trained` refuses to drive an env
whose options differ, with one line that lists every difference (``field: trained vs
now``), unless ``allow_mismatch=True``. Fields that change neither what the model observes
nor what its commands do are not compared (:data:`UNCOMPARED_OPTIONS`): episode length,
termination tolerances, reward weights and the info-only settings, so the same model can be
scored under any episode cap or reward weights. Where the provenance is unknown — no
``train.json``, or one written before ``env_options`` were recorded, which holds only the
overrides given then — what is known is still compared and a :class:`ProvenanceWarning`
(on stderr, once per model) says the rest could not be checked.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from baselines.sb3 import SB3Policy
from baselines.train_record import action_convention, model_file, training_summary
from vform_env.config import EnvConfig, env_options

__all__ = [
    "RENAMED_OPTIONS",
    "UNCOMPARED_OPTIONS",
    "EnvMismatchError",
    "ProvenanceWarning",
    "check_env_options",
    "check_envs_options",
    "check_init_options",
    "env_options",
    "load_trained",
    "model_file",
    "training_summary",
    "warn_provenance",
]

# EnvConfig fields a feed-forward policy is indifferent to: they shape episode length, where
# an episode starts, termination, the reward (which one and its weights), or only infos
# (which SB3Policy never reads). obstacle_filter_radius is
# compared: the obstacle cells of an observation are drawn from that search.
UNCOMPARED_OPTIONS = frozenset(
    {
        "max_steps",
        "extra_time",
        "goal_tolerance",
        "slot_tolerance",
        "formation",
        "consensus",
        "obstacle",
        "effort",
        "collision",
        "reward",
        "tracking",
        "heading",
        "clearance",
        "separation",
        "contact",
        "control",
        "tracking_scale",
        "clearance_margin",
        "random_start",
        "obstacle_radius",
        "safety_radius",
        "max_obstacles",
        "reference_horizon",
        "sensing_radius",
        "max_moving",
    }
)


# EnvConfig fields renamed since models were first saved (v0 of the env took the controller's
# names for the quantities both have): a train.json written before reads under the new names.
RENAMED_OPTIONS = {
    "local_radius": "obstacle_filter_radius",
    "local_obstacles": "max_obstacles",
    "barrier_inner": "obstacle_radius",
    "barrier_outer": "safety_radius",
}


class EnvMismatchError(ValueError):
    """A trained model asked to drive an env built with other options than its training's."""


class ProvenanceWarning(UserWarning):
    """A model's training env options are unknown (in part), so they could not be checked."""


def _as_recorded_now(recorded: dict[str, Any]) -> dict[str, Any]:
    """A train.json's ``env_options`` under today's names and conventions: renamed fields
    (:data:`RENAMED_OPTIONS`), and a ``length_scale`` of ``None`` (alone, or among a
    suite's values), which the env recorded before it resolved the scale (it then stood for
    the scenario's, always 1 when left unresolved), as 1.0."""
    out = {RENAMED_OPTIONS.get(name, name): value for name, value in recorded.items()}
    scale = out.get("length_scale")
    if scale is None and "length_scale" in out:
        out["length_scale"] = 1.0
    elif isinstance(scale, list):  # a suite's tasks at several scales, some unresolved
        out["length_scale"] = [1.0 if value is None else value for value in scale]
    return out


def _matches(trained: Any, now: Any) -> bool:
    # A list records a field that differed between a suite's training scenarios.
    return now in trained if isinstance(trained, list) else now == trained


def check_env_options(spec: str, model: str | Path, env, allow_mismatch: bool = False) -> list[str]:
    """Refuses to let the model file ``model`` drive ``env`` when its training options differ.

    Args:
        spec: The policy's name, for the messages (e.g. ``ppo:runs/ppo/model.zip``).
        model: The model file.
        env: The env it would drive.
        allow_mismatch: Return the differences as a warning instead of raising.

    Returns:
        The warnings to give (:func:`warn_provenance`): differences allowed, or what could
        not be checked.

    Raises:
        EnvMismatchError: A compared option differs (the message lists each one).
        ValueError: The ``train.json`` found is unreadable.
    """
    summary_path, summary = training_summary(model)
    now = env_options(env)
    if now is None:
        return [f"{spec}: the env is not a vform env, its options were not checked"]
    recorded = None if summary is None else summary.get("env_options")
    complete = isinstance(recorded, dict)
    if not complete:
        # An older train.json knows only the overrides given at training.
        recorded = {} if summary is None else summary.get("env_overrides") or {}
        if not isinstance(recorded, dict):
            raise ValueError(f"{summary_path}: env_overrides is not an object")
    recorded = _as_recorded_now(recorded)
    differences = [
        f"{name}: {recorded[name]!r} trained vs {now[name]!r} now"
        for name in EnvConfig.field_names()
        if name in recorded
        and name not in UNCOMPARED_OPTIONS
        and not _matches(recorded[name], now[name])
    ]
    if differences and not allow_mismatch:
        raise EnvMismatchError(
            f"{spec} was trained under other env options ({summary_path}): "
            + "; ".join(differences)
            + " (build the env with the training's options, or pass --allow-mismatch)"
        )
    messages = []
    if differences:
        messages.append(f"{spec}: driving an env unlike its training's: " + "; ".join(differences))
    if summary is None:
        messages.append(
            f"{spec}: no train.json beside the model, so the env options it was trained "
            "under are unknown and were not checked"
        )
    elif not complete:
        messages.append(
            f"{spec}: {summary_path} predates env_options; only the overrides it records "
            "were checked"
        )
    return messages


def _covers(trained: Any, now: Any) -> bool:
    """Every value of ``now`` (a list: a suite's, which differ) is one ``trained`` had."""
    values = now if isinstance(now, list) else [now]
    return all(_matches(trained, value) for value in values)


def check_init_options(spec: str, model: str | Path, options: dict[str, Any]) -> list[str]:
    """Refuses to start a training of env options ``options`` (:func:`baselines.
    training_envs.training_options`: a list where a suite's tasks differ) from the model
    file ``model`` when its ``train.json`` records other ones (``vform train --init``):
    a policy is only a head start on the observations and commands it was trained on.

    Returns:
        The warnings to give (:func:`warn_provenance`): what could not be checked.

    Raises:
        EnvMismatchError: A compared option differs (the message lists each one).
        ValueError: The ``train.json`` found is unreadable.
    """
    summary_path, summary = training_summary(model)
    recorded = None if summary is None else summary.get("env_options")
    if not isinstance(recorded, dict):
        return [
            f"{spec}: no train.json with env_options beside the model, so the env options "
            "it was trained under are unknown and were not checked"
        ]
    recorded = _as_recorded_now(recorded)
    differences = [
        f"{name}: {recorded[name]!r} trained vs {options[name]!r} now"
        for name in EnvConfig.field_names()
        if name in recorded
        and name in options
        and name not in UNCOMPARED_OPTIONS
        and not _covers(recorded[name], options[name])
    ]
    if differences:
        raise EnvMismatchError(
            f"{spec} was trained under other env options ({summary_path}): "
            + "; ".join(differences)
            + " (train with the same --set options and scenarios)"
        )
    return []


def check_envs_options(
    spec: str, model: str | Path, envs: Sequence, allow_mismatch: bool = False
) -> list[str]:
    """:func:`check_env_options` against every env of ``envs``, each warning once however
    many envs share it."""
    messages: list[str] = []
    for env in envs:
        for message in check_env_options(spec, model, env, allow_mismatch):
            if message not in messages:
                messages.append(message)
    return messages


def warn_provenance(messages: list[str]) -> None:
    """Gives each message of :func:`check_env_options` as a :class:`ProvenanceWarning`;
    Python's default filter shows a message once per place it is warned from."""
    for message in messages:
        warnings.warn(message, ProvenanceWarning, stacklevel=4)


def load_trained(
    kind: str,
    path: str | Path,
    envs: Sequence,
    allow_mismatch: bool = False,
    name: str | None = None,
    trust_pickle: bool = False,
):
    """The saved ``kind`` (``"ppo"``, ``"sac"``, ``"bc"``, ``"dagger"``) model at ``path``
    as a policy for ``envs[0]``, after checking it against every env of ``envs`` (options,
    then spaces); each warning is given once however many envs share it. The caller has
    parsed the policy spec (:meth:`vform_eval.policies.PolicySpec.parse`); ``name`` is how
    messages call the model (default ``KIND:PATH``); ``trust_pickle`` lets SB3 unpickle
    the file's pickled entries (else they are replaced or refused: :func:`SB3Policy.load`).

    Raises:
        FileNotFoundError: No model at ``path``.
        EnvMismatchError: The model's training env options differ from an env's.
        ValueError: Not a loadable model, or its spaces differ from an env's.
    """
    name = f"{kind}:{path}" if name is None else name
    model = model_file(path)
    if not model.is_file():
        raise FileNotFoundError(f"{kind} model {model} not found")
    # Before loading: a mismatch explains itself better than the space check would.
    messages = check_envs_options(name, model, envs, allow_mismatch)
    policy = SB3Policy.load(
        kind, model, envs[0], actions=action_convention(model), trust_pickle=trust_pickle
    )
    for env in envs[1:]:
        policy.for_env(env, name)
    warn_provenance(messages)
    return policy
