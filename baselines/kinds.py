"""The policy kinds ``baselines`` provides, as :mod:`vform_eval.policies` builds them: the
one door from the evaluation into this package (a declared import, which
``tests/test_layers.py`` sees).

* :data:`PLAIN`: ``pf`` and ``random``, each called as ``(env, seed)``;
* :data:`SAVED`: the kinds that load a saved model (``ppo:PATH`` and the others), each
  called as ``(kind, path, envs, allow_mismatch, name, trust_pickle)`` and returning a
  model whose ``for_env(env, name)`` is a :class:`vform_model.policy.Policy`.

Importing this module loads neither torch nor Ray: a saved kind's loader imports its
backend (SB3 for the ``rl`` extra, RLlib for ``rllib``, TorchRL for ``marl``) when a spec
asks for it, so ``vform run --policy dmpc`` needs none of them. A missing backend is a
one-line ``ValueError`` naming the extra to install.
"""

from __future__ import annotations

from collections.abc import Callable
from types import MappingProxyType
from typing import Any

from baselines.classic import PotentialFieldPolicy, RandomPolicy

__all__ = ["EXTRAS", "PLAIN", "SAVED"]

EXTRAS = MappingProxyType(
    {"ppo": "rl", "sac": "rl", "bc": "rl", "dagger": "rl", "rllib": "rllib", "mappo": "marl"}
)
"""The optional extra each saved kind's backend is installed by."""


def _missing(kind: str, exc: ModuleNotFoundError) -> ValueError | None:
    """The one-line error for a saved kind whose backend is not installed (``None`` when the
    missing module is vform's own: that is a bug, not a missing extra)."""
    if exc.name is None or exc.name.split(".")[0] in ("baselines", "vform_eval"):
        return None
    return ValueError(
        f"policy kind {kind!r} needs {exc.name}, which is not installed "
        f"(pip install 'vform[{EXTRAS[kind]}]')"
    )


def _load_sb3(kind: str, *args: Any):
    try:
        from baselines.provenance import load_trained  # SB3 and torch: the rl extra
    except ModuleNotFoundError as exc:
        raise _missing(kind, exc) or exc from None
    return load_trained(kind, *args)


def _load_rllib(kind: str, *args: Any):
    try:
        from baselines.rllib_policy import load_rllib  # Ray: the rllib extra
    except ModuleNotFoundError as exc:
        raise _missing(kind, exc) or exc from None
    return load_rllib(kind, *args)


def _load_mappo(kind: str, *args: Any):
    try:
        from baselines.mappo import load_mappo  # TorchRL: the marl extra
    except ModuleNotFoundError as exc:
        raise _missing(kind, exc) or exc from None
    return load_mappo(kind, *args)


PLAIN: MappingProxyType[str, Callable] = MappingProxyType(
    {"pf": lambda env, seed: PotentialFieldPolicy(env), "random": RandomPolicy}
)
"""The plain kinds: name -> ``factory(env, seed)``."""

SAVED: MappingProxyType[str, Callable] = MappingProxyType(
    {
        **{kind: _load_sb3 for kind in ("ppo", "sac", "bc", "dagger")},
        "rllib": _load_rllib,
        "mappo": _load_mappo,
    }
)
"""The saved kinds: name -> ``load(kind, path, envs, allow_mismatch, name, trust_pickle)``."""
