"""The constructors of a versioned entry point (:mod:`vform_env.vform_v1`, ``vform_v2``).

A version is the :class:`vform_env.env.VFormationEnv` with some options set unless given
(:func:`constructors`); the env names the version its options are in its
``metadata["name"]``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from vform_env.config import EnvConfig
from vform_env.env import VFormationEnv
from vform_env.scenario import Scenario

__all__ = ["constructors"]


def constructors(
    name: str, defaults: dict[str, Any]
) -> tuple[Callable[..., VFormationEnv], Callable[..., Any], Callable[..., Any]]:
    """``(parallel_env, raw_env, env)`` of the version ``name``: the env with ``defaults``
    unless the caller gives those options (arguments: :mod:`vform_env.env`, *Arguments*;
    ``max_cycles`` is one of the ``overrides``, PettingZoo's name for ``max_steps``)."""
    unknown = set(defaults) - set(EnvConfig.field_names())
    if unknown:
        raise ValueError(f"{name}: unknown option(s) {sorted(unknown)}")

    def parallel_env(
        scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
    ) -> VFormationEnv:
        return VFormationEnv(scenario, render_mode=render_mode, **{**defaults, **overrides})

    def raw_env(
        scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
    ) -> parallel_to_aec_wrapper:
        return parallel_to_aec_wrapper(parallel_env(scenario, render_mode=render_mode, **overrides))

    def env(
        scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
    ) -> OrderEnforcingWrapper:
        return OrderEnforcingWrapper(raw_env(scenario, render_mode=render_mode, **overrides))

    parallel_env.__doc__ = f"The parallel env of {name} (options: :mod:`vform_env.env`)."
    raw_env.__doc__ = f"The AEC form of {name}'s :func:`parallel_env` without wrappers."
    env.__doc__ = f"The AEC form of {name}'s :func:`parallel_env`, in ``OrderEnforcingWrapper``."
    for function in (parallel_env, raw_env, env):
        function.__module__ = f"vform_env.{name}"
        function.__qualname__ = function.__name__
    return parallel_env, raw_env, env
