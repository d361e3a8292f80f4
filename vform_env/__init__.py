"""vform_env: a PettingZoo environment of omnidirectional robots flying a V among grid obstacles.

``parallel_env(scenario=..., **overrides)`` is the parallel API, ``env(...)`` the AEC form.
See :mod:`vform_env.env` for spaces, observations, rewards and arguments.
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec

from vform_env.config import EnvConfig
from vform_env.env import VFormationEnv
from vform_env.gridmap import GridMap, MapFormatError
from vform_env.scenario import Scenario
from vform_env.trajectory import ReferenceTrajectory
from vform_model.formation import Formation, FormationSpec

__all__ = [
    "EnvConfig",
    "Formation",
    "FormationSpec",
    "GridMap",
    "MapFormatError",
    "ReferenceTrajectory",
    "Scenario",
    "VFormationEnv",
    "env",
    "parallel_env",
]


def parallel_env(
    scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
) -> VFormationEnv:
    """The parallel env (see :mod:`vform_env.env`)."""
    return VFormationEnv(scenario, render_mode=render_mode, **overrides)


def env(scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any):
    """The AEC form of :func:`parallel_env`."""
    return parallel_to_aec(parallel_env(scenario, render_mode=render_mode, **overrides))
