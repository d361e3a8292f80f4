"""``vform_v2``: the current version of the env, made for learning (PettingZoo's naming).

``from vform_env import vform_v2`` gives :func:`parallel_env`, :func:`raw_env` and :func:`env`
as :mod:`vform_env.vform_v1` does, over the same dynamics, scenarios, infos and termination,
with the two options :data:`DEFAULTS` names set for learning:

* ``reward="learning"``: bounded, named terms of order 1 (:mod:`vform_env.rewards`) instead
  of the paper's stage cost;
* ``observation="v2"``: normalised entries, the free range in body-frame sectors instead of a
  list of obstacle cells, and the nearest robots of the range sensor
  (:mod:`vform_env.env`, *Observations*).

Any option may still be given (``reward="paper"`` gives v2's observations with v1's reward).
A policy reading infos, the DMPC's among them, drives the same trajectories in both versions
(bit for bit): the reward and the observations are all that differ, and what
``vform compare`` scores reads neither. ``"vform/VFormation-v2"`` in PettingZoo's registry,
and what the unversioned ``vform_env.parallel_env`` / ``env`` / ``raw_env`` build.
"""

from __future__ import annotations

from vform_env.versions import constructors

__all__ = ["DEFAULTS", "env", "parallel_env", "raw_env"]

DEFAULTS = {"reward": "learning", "observation": "v2"}
"""The options v2 sets unless given."""

parallel_env, raw_env, env = constructors("vform_v2", DEFAULTS)
