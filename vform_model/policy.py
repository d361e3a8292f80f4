"""The policy protocol: what every controller, baseline and learned policy implements, and
what the evaluation (:mod:`vform_eval`) drives, the DMPC included, with one code path.

A policy is any object with two methods::

    class MyPolicy:
        def __init__(self, env, seed=0):          # how vform builds it (see below)
            self.agents = env.possible_agents

        def reset(self) -> None:                  # before each episode
            ...

        def act(self, observations: dict, infos: dict) -> dict:
            # every control step: {agent: observation}, {agent: info} in,
            # {agent: action} out for the agents present (an action is a (3,) array
            # (vx, vy, omega) within the env's action box)
            return {agent: np.zeros(3, np.float32) for agent in observations}

It may also expose ``last_report`` (the last step's solve times, iterations and cycle
time) and ``stats.fallbacks``, which the episode record keeps.

**Building one by name.** ``vform run --policy``, ``vform compare --policies`` and
``vform sweep --policies`` take, besides vform's own names (``dmpc``, ``ppo:PATH``, ...):

* ``package.module:Name``: an importable class or factory, called as ``Name(env)``, or as
  ``Name(env, seed=seed)`` when it takes a ``seed`` argument (the episode's seed);
* a name another package registers in the entry-point group :data:`ENTRY_POINT_GROUP`
  (``vform.policies``), whose value is such a ``package.module:Name``. In that package's
  ``pyproject.toml``::

      [project.entry-points."vform.policies"]
      my-policy = "mypkg.policies:MyPolicy"

Naming a policy imports the module that defines it: this runs that package's code, as
``python -m`` would. Saved models (``ppo:PATH`` and the others) never run code from the file.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

__all__ = ["ENTRY_POINT_GROUP", "Policy", "is_policy"]

ENTRY_POINT_GROUP = "vform.policies"
"""The entry-point group in which a package registers its policies by name."""


@runtime_checkable
class Policy(Protocol):
    """``reset()`` before the episode, then ``act(observations, infos)`` every control step,
    returning an action per agent present."""

    def reset(self) -> None: ...

    def act(self, observations: dict, infos: dict) -> dict: ...


def is_policy(obj: object) -> bool:
    """Whether ``obj`` has callable ``reset`` and ``act`` (the protocol, checked by value:
    a class that merely names them as attributes is not one)."""
    return callable(getattr(obj, "reset", None)) and callable(getattr(obj, "act", None))
