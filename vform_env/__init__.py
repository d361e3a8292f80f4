"""vform_env: a PettingZoo environment of omnidirectional robots flying a V among grid obstacles.

``parallel_env(scenario=..., **overrides)`` is the parallel API, ``env(...)`` the AEC form
(in PettingZoo's ``OrderEnforcingWrapper``) and ``raw_env(...)`` the AEC form without
wrappers: those of :mod:`vform_env.vform_v2`, the current version, which
``from vform_env import vform_v2`` names explicitly (``vform_v1``: the first version, kept
as it was). Importing this package registers both in PettingZoo's registry
(:mod:`vform_env.registration`): ``pettingzoo.make("parallel", "vform/VFormation-v2")``.
``VectorVFormationEnv(scenario, num_envs=B, **options)`` (:mod:`vform_env.vector`) is B of
them as one array-native gymnasium vector env. See :mod:`vform_env.env` for spaces,
observations, infos, rewards, arguments and the version history.
"""

from __future__ import annotations

from vform_env import registration, vform_v1, vform_v2
from vform_env.config import EnvConfig
from vform_env.env import VFormationEnv
from vform_env.gridmap import GridMap, MapFormatError
from vform_env.scenario import Scenario
from vform_env.trajectory import ReferenceTrajectory
from vform_env.vector import VectorVFormationEnv
from vform_env.vform_v2 import env, parallel_env, raw_env
from vform_model.formation import Formation, FormationSpec

registration.register()

__all__ = [
    "EnvConfig",
    "Formation",
    "FormationSpec",
    "GridMap",
    "MapFormatError",
    "ReferenceTrajectory",
    "Scenario",
    "VFormationEnv",
    "VectorVFormationEnv",
    "env",
    "parallel_env",
    "raw_env",
    "vform_v1",
    "vform_v2",
]
