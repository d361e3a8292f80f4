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


def _load(kind: str, *args: Any):
    """Loads a saved model of ``kind`` with its backend's loader, imported only now."""
    try:
        if kind == "rllib":
            from baselines.rllib_policy import load_rllib as load  # Ray: the rllib extra
        elif kind == "mappo":
            from baselines.mappo import load_mappo as load  # TorchRL: the marl extra
        else:
            from baselines.provenance import load_trained as load  # SB3, torch: the rl extra
    except ModuleNotFoundError as exc:
        raise _missing(kind, exc) or exc from None
    return load(kind, *args)


PLAIN: MappingProxyType[str, Callable] = MappingProxyType(
    {"pf": lambda env, seed: PotentialFieldPolicy(env), "random": RandomPolicy}
)
"""The plain kinds: name -> ``factory(env, seed)``."""

SAVED: MappingProxyType[str, Callable] = MappingProxyType({kind: _load for kind in EXTRAS})
"""The saved kinds: name -> ``load(kind, path, envs, allow_mismatch, name, trust_pickle)``."""
