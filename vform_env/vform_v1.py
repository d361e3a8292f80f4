"""``vform_v1``: the env's first versioned entry point, as PettingZoo names its environments.

``from vform_env import vform_v1`` gives the three constructors PettingZoo's own envs have:

* :func:`parallel_env` — the parallel env, :class:`vform_env.env.VFormationEnv`;
* :func:`raw_env` — its AEC form without wrappers (``parallel_to_aec_wrapper``);
* :func:`env` — the AEC form as users get it: ``raw_env`` inside PettingZoo's
  ``OrderEnforcingWrapper`` (what ``pettingzoo.utils.conversions.parallel_to_aec`` builds).

They are what PettingZoo's registry makes for ``"vform/VFormation-v1"``
(:mod:`vform_env.registration`): the paper's stage cost as the reward and the v1
observation layout (:data:`DEFAULTS`), kept exactly as they were when v2 came. The version
is bumped whenever a change would make old results incomparable or old clients break
(spaces, infos, dynamics, rewards, termination); the history is in :mod:`vform_env.env`'s
docstring. The unversioned ``vform_env.parallel_env`` / ``env`` / ``raw_env`` are the
current version's (:mod:`vform_env.vform_v2`).
"""

from __future__ import annotations

from vform_env.versions import constructors

__all__ = ["DEFAULTS", "env", "parallel_env", "raw_env"]

DEFAULTS = {"reward": "paper", "observation": "v1"}
"""The options v1 fixes unless given (:class:`vform_env.EnvConfig`'s own defaults)."""

parallel_env, raw_env, env = constructors("vform_v1", DEFAULTS)
