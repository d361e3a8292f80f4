"""The env in PettingZoo's registry (pettingzoo >= 1.28): done on ``import vform_env``.

``pettingzoo.make("parallel", "vform/VFormation-v2", scenario="corridor", max_cycles=200)``
builds :func:`vform_env.vform_v2.parallel_env`, ``pettingzoo.make("aec", ...)`` its AEC form
:func:`vform_env.vform_v2.env` (``"vform/VFormation-v1"`` the first version's); the
unversioned ``"vform/VFormation"`` resolves to the latest version. Entry points are
``"module:attribute"`` strings, so registering imports nothing more.
"""

from __future__ import annotations

import pettingzoo

__all__ = ["ENV_IDS", "register"]

# id -> the module whose parallel_env / env the registry makes.
ENV_IDS = {
    "vform/VFormation-v1": "vform_env.vform_v1",
    "vform/VFormation-v2": "vform_env.vform_v2",
}


def register() -> None:
    """Registers every id of :data:`ENV_IDS` in both registries, unless already there (a
    reload of vform_env must not make PettingZoo warn that it overrides them)."""
    for env_id, module in ENV_IDS.items():
        for env_type, registry, attribute in (
            ("parallel", pettingzoo.parallel_registry, "parallel_env"),
            ("aec", pettingzoo.aec_registry, "env"),
        ):
            if env_id not in registry:
                pettingzoo.register(env_type, env_id, entry_point=f"{module}:{attribute}")
