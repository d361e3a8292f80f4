"""``vform_v1``: the env's versioned entry point, as PettingZoo names its environments.

``from vform_env import vform_v1`` gives the three constructors PettingZoo's own envs have:

* :func:`parallel_env` — the parallel env, :class:`vform_env.env.VFormationEnv`;
* :func:`raw_env` — its AEC form without wrappers (``parallel_to_aec_wrapper``);
* :func:`env` — the AEC form as users get it: ``raw_env`` inside PettingZoo's
  ``OrderEnforcingWrapper`` (what ``pettingzoo.utils.conversions.parallel_to_aec`` builds).

They are what PettingZoo's registry makes for ``"vform/VFormation-v1"``
(:mod:`vform_env.registration`). The version is bumped whenever a change would make old
results incomparable or old clients break (spaces, infos, dynamics, rewards, termination);
the history is in :mod:`vform_env.env`'s docstring. The unversioned
``vform_env.parallel_env`` / ``env`` / ``raw_env`` are these, the current version.
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from vform_env.env import VFormationEnv
from vform_env.scenario import Scenario

__all__ = ["env", "parallel_env", "raw_env"]


def parallel_env(
    scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
) -> VFormationEnv:
    """The parallel env (arguments: :mod:`vform_env.env`, section *Arguments*; ``max_cycles``
    is one of the ``overrides`` here, PettingZoo's name for ``max_steps``)."""
    return VFormationEnv(scenario, render_mode=render_mode, **overrides)


def raw_env(
    scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
) -> parallel_to_aec_wrapper:
    """The AEC form of :func:`parallel_env` without wrappers."""
    return parallel_to_aec_wrapper(parallel_env(scenario, render_mode=render_mode, **overrides))


def env(
    scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
) -> OrderEnforcingWrapper:
    """The AEC form of :func:`parallel_env`, in PettingZoo's ``OrderEnforcingWrapper``."""
    return OrderEnforcingWrapper(raw_env(scenario, render_mode=render_mode, **overrides))
