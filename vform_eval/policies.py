"""Policies by name, as the command line spells them: ``dmpc``, ``pf``, ``random``,
``ppo:PATH``, ``sac:PATH``, ``bc:PATH``, ``dagger:PATH`` (saved models SB3's PPO loads),
``rllib:PATH`` (an RLlib run or checkpoint), ``mappo:PATH`` (a MAPPO actor of ``vform train
--algo mappo``), and the alternative MPC architectures
``dmpc-jacobi``, ``dmpc-flat``, ``cmpc`` (:mod:`controllers.architectures`). Any of them
may end in ``+shield`` (``random+shield``, ``ppo:PATH+shield``): its commands then pass
through the DMPC's safety shield (:class:`controllers.shield.ShieldedPolicy`, a one-step
MPC safety filter: each robot's local problem with the tracking replaced by a pull toward
the policy's command, barriers, separation and bounds kept).

Every MPC architecture is of kind ``dmpc``: it takes the DMPC's options (``--solver``,
``--dmpc``, the env's length scale) and records them like the DMPC; ``PolicySpec.architecture``
says which one. ``dmpc`` itself is :class:`controllers.policy.DMPCPolicy`, the others
:class:`controllers.architectures.ArchitecturePolicy` (which also counts each step's
messages and communication rounds: :func:`controllers.architectures.traffic_of`).

A shielded spec keeps its kind (``random+shield`` is of kind ``random``) and says
``shield``; the shield takes the DMPC's config like the DMPC (``--dmpc``, the env's length
scale: :meth:`PolicyFactory.config_for`, :attr:`PolicySpec.uses_dmpc`). The suffix is the
last ``+shield`` of the spec; a path may contain ``+`` (only a plain kind's ``+`` is read
as a suffix, and an unknown one is an error).

This module owns the policy names (:data:`POLICY_NAMES`, :data:`TRAINED_KINDS`), the one
parser of spec strings (:meth:`PolicySpec.parse`: nothing else in vform splits a spec),
the DMPC's config as a run or a comparison asks for it (:func:`dmpc_config`) and the
building of policies (:class:`PolicyFactory`, :func:`make_policy`). Every policy is driven
through one protocol (:class:`vform_eval.rollout.Policy`: ``reset()`` and
``act(observations, infos) -> actions``). :class:`PolicyFactory` builds the policies of a
run or a comparison from parsed specs, loading each saved model once and checking it
against every env it will drive.

The DMPC is this package's own dependency; the RL baselines and the classical controllers
are named in :data:`BASELINE_FACTORIES` as ``"module:attribute"`` and imported when a spec
asks for them, so ``vform run --policy dmpc`` loads neither ``baselines`` nor torch (the
``rl`` extra) nor Ray (the ``rllib`` extra). A new policy kind is one entry there.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from controllers.architectures import ARCHITECTURES, ArchitecturePolicy
from controllers.config import DMPCConfig
from controllers.policy import DMPCPolicy
from controllers.shield import ShieldedPolicy

__all__ = [
    "BASELINE_FACTORIES",
    "POLICY_NAMES",
    "SAVED_KINDS",
    "SHIELD_SUFFIX",
    "TRAINED_KINDS",
    "PolicyFactory",
    "PolicySpec",
    "dmpc_config",
    "make_policy",
]

TRAINED_KINDS = ("ppo", "sac", "bc", "dagger")
"""SB3 kinds that take a saved model as ``KIND:PATH`` (``baselines.sb3.ALGORITHMS``' keys;
``bc`` and ``dagger`` are imitation-learned policies saved as PPO models)."""
SAVED_KINDS = (*TRAINED_KINDS, "rllib", "mappo")
"""Every kind that takes a saved model as ``KIND:PATH``."""
_PLAIN_KINDS = ("dmpc", "pf", "random")
BASELINE_FACTORIES = MappingProxyType(
    {
        "pf": "baselines.classic:PotentialFieldPolicy",  # called as (env)
        "random": "baselines.classic:RandomPolicy",  # called as (env, seed)
        # Saved models: (kind, path, envs, allow_mismatch, name) -> a policy for envs[0],
        # checked against every env; then its for_env(env, name) per episode's env.
        "trained": "baselines.provenance:load_trained",
        # The same for an RLlib run or checkpoint (rllib:PATH): needs the rllib extra.
        "rllib_trained": "baselines.rllib_policy:load_rllib",
        # And for a MAPPO actor (mappo:PATH, baselines.mappo): needs TorchRL (the marl extra).
        "mappo_trained": "baselines.mappo:load_mappo",
    }
)
_VARIANTS = tuple(a for a in ARCHITECTURES if a != "dmpc")  # the other MPC architectures
SHIELD_SUFFIX = "+shield"
"""Ends any spec whose commands pass through the DMPC's safety shield."""
POLICY_NAMES = (
    *_PLAIN_KINDS,
    *_VARIANTS,
    *(f"{kind}:PATH" for kind in SAVED_KINDS),
    f"POLICY{SHIELD_SUFFIX}",
)
"""Every policy spec, as help texts and error messages list them."""


# The optional extra each factory's module needs, for the error when it is not installed.
_EXTRAS = {"rllib_trained": "rllib", "mappo_trained": "marl"}


def _resolve(name: str) -> Any:
    module, _, attribute = BASELINE_FACTORIES[name].partition(":")
    try:
        return getattr(importlib.import_module(module), attribute)
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] in ("baselines", "vform_eval"):
            raise
        extra = _EXTRAS.get(name, "rl")
        raise ValueError(
            f"{BASELINE_FACTORIES[name]} needs {exc.name}, which is not installed "
            f"(pip install 'vform[{extra}]')"
        ) from None


@dataclass(frozen=True)
class PolicySpec:
    """A parsed policy spec.

    Attributes:
        text: The spec as given (``ppo:runs/ppo/model.zip``); the policy's name in tables.
        kind: ``dmpc`` (every MPC architecture), ``pf``, ``random``, ``ppo``, ``sac`` or
            ``rllib``.
        path: The saved model of a trained kind, else ``None``.
        architecture: For kind ``dmpc``, which of
            :data:`controllers.architectures.ARCHITECTURES` (``dmpc``, ``dmpc-jacobi``,
            ``dmpc-flat``, ``cmpc``); ``None`` for the other kinds.
        shield: The spec ends in ``+shield``: the policy's commands pass through the
            DMPC's safety shield (``text`` keeps the suffix, ``kind`` and ``path`` are the
            inner policy's).
    """

    text: str
    kind: str
    path: str | None
    architecture: str | None = None
    shield: bool = False

    @classmethod
    def parse(cls, text: str) -> PolicySpec:
        """Raises a one-line ``ValueError`` for an unknown kind, a path where none belongs,
        a trained kind without one (the message lists the valid names), ``+shield`` given
        twice or another ``+`` suffix."""
        full = str(text).strip()
        if full.endswith(SHIELD_SUFFIX):
            inner = full[: -len(SHIELD_SUFFIX)].rstrip()
            if inner.endswith(SHIELD_SUFFIX):
                raise ValueError(f"policy {full!r}: {SHIELD_SUFFIX} is given twice")
            spec = cls.parse(inner)
            return dataclasses.replace(spec, text=full, shield=True)
        kind, sep, path = full.partition(":")
        if not sep and "+" in kind:
            suffix = kind.rpartition("+")[2]
            example = kind.partition("+")[0] or "random"
            raise ValueError(
                f"policy {full!r}: unknown suffix '+{suffix}' (the one suffix is "
                f"{SHIELD_SUFFIX}, e.g. {example}{SHIELD_SUFFIX})"
            )
        if kind not in (*_PLAIN_KINDS, *_VARIANTS, *SAVED_KINDS):
            raise ValueError(f"unknown policy {text!r}; choose from {', '.join(POLICY_NAMES)}")
        if kind in SAVED_KINDS and not path:
            raise ValueError(f"policy {text!r}: give the saved model as {kind}:PATH")
        if kind not in SAVED_KINDS and sep:
            raise ValueError(
                f"policy {text!r}: {kind} takes no path (only "
                f"{' / '.join(f'{k}:PATH' for k in SAVED_KINDS)} do)"
            )
        if kind in ARCHITECTURES:  # dmpc and its variants: one kind, the DMPC's options
            return cls(full, "dmpc", None, kind)
        return cls(full, kind, path or None)

    @property
    def trained(self) -> bool:
        """A saved model (``ppo:PATH`` / ``sac:PATH`` / ``bc:PATH`` / ``dagger:PATH`` /
        ``rllib:PATH``)."""
        return self.kind in SAVED_KINDS

    @property
    def uses_dmpc(self) -> bool:
        """Whether the policy runs the DMPC's config: an MPC architecture or a shield (so
        ``--dmpc`` options apply and are recorded)."""
        return self.kind == "dmpc" or self.shield

    @property
    def inner(self) -> PolicySpec:
        """The spec without its shield (itself when it has none)."""
        if not self.shield:
            return self
        text = self.text[: -len(SHIELD_SUFFIX)].rstrip()
        return dataclasses.replace(self, text=text, shield=False)

    @property
    def loader(self) -> str:
        """A saved kind's loader in :data:`BASELINE_FACTORIES`."""
        return {"rllib": "rllib_trained", "mappo": "mappo_trained"}.get(self.kind, "trained")

    @property
    def short_name(self) -> str:
        """``ppo:runs/ppo_open/model.zip`` -> ``ppo:ppo_open`` (``rllib:runs/a/checkpoint`` ->
        ``rllib:a``), with ``+shield`` kept (``ppo:ppo_open+shield``); the text itself
        otherwise."""
        if self.shield:
            return self.inner.short_name + SHIELD_SUFFIX
        if self.path is None:
            return self.text
        where = Path(self.path)
        # A run folder's model: named by the folder (rllib's checkpoint is a folder too).
        label = where.parent.name if where.name in ("model.zip", "checkpoint") else where.stem
        return f"{self.kind}:{label}" if label else self.text


def dmpc_config(solver: str = "sqp", dmpc: Mapping[str, Any] | None = None) -> DMPCConfig:
    """The DMPC's config: the :class:`controllers.DMPCConfig` fields ``dmpc`` over the
    defaults, with the backend ``solver``.

    Raises:
        ValueError: An unknown field or a bad value (one line naming it), or a ``solver``
            entry in ``dmpc`` that differs from ``solver``.
    """
    dmpc = dict(dmpc or {})
    if "solver" in dmpc and dmpc["solver"] != solver:
        raise ValueError(
            f"the solver is given twice: {solver!r} and dmpc solver={dmpc['solver']!r}"
        )
    return DMPCConfig.from_dict({**dmpc, "solver": solver})


class PolicyFactory:
    """Builds the policies ``specs`` for episodes on ``envs``, everything checked up front.

    Args:
        specs: Policy specs (strings or :class:`PolicySpec`).
        envs: Every env the policies will drive; a saved model is loaded once and checked
            against each (its ``train.json`` env options, then its spaces).
        solver: The DMPC backend (``DMPCConfig.solver``).
        dmpc: Other :class:`controllers.DMPCConfig` fields for the DMPC.
        allow_mismatch: Let saved models drive envs built with other options than their
            ``train.json`` records (a warning lists the differences).
        trust_pickle: Let a saved model's pickles be unpickled where vform cannot read
            them as data (``--trust-pickle``: they run code when loaded). Off, such a file
            is refused (:mod:`baselines.safe_load`).

    Raises:
        ValueError: A bad spec, a bad DMPC option, or a saved model that does not fit an env.
        FileNotFoundError: No saved model at a ``PATH``.
    """

    def __init__(
        self,
        specs: Sequence[str | PolicySpec],
        envs: Sequence,
        solver: str = "sqp",
        dmpc: Mapping[str, Any] | None = None,
        allow_mismatch: bool = False,
        trust_pickle: bool = False,
    ) -> None:
        self.specs = [s if isinstance(s, PolicySpec) else PolicySpec.parse(s) for s in specs]
        self.dmpc_config = dmpc_config(solver, dmpc)
        self._solver, self._dmpc = solver, dict(dmpc or {})
        self._scaled: dict[float, DMPCConfig] = {}
        self._models: dict[str, Any] = {}
        for spec in self.specs:
            inner = spec.inner
            if inner.trained and inner.text not in self._models:
                self._models[inner.text] = _resolve(inner.loader)(
                    inner.kind, inner.path, list(envs), allow_mismatch, inner.text, trust_pickle
                )

    def config_for(self, env) -> DMPCConfig:
        """The DMPC's config for ``env``: at the env's length scale unless the DMPC options
        give one (a suite may mix scales: one config per scale, built once)."""
        scale = float(getattr(getattr(env, "unwrapped", env), "length_scale", 1.0))
        if "length_scale" in self._dmpc or scale == 1.0:
            return self.dmpc_config
        if scale not in self._scaled:
            options = {**self._dmpc, "length_scale": scale}
            self._scaled[scale] = dmpc_config(self._solver, options)
        return self._scaled[scale]

    def make(self, spec: str | PolicySpec, env, seed: int = 0):
        """A fresh policy ``spec`` for ``env`` (``seed``: the random policy's); a shielded
        spec's inner policy wrapped in :class:`controllers.shield.ShieldedPolicy` with the
        DMPC's config for ``env``."""
        spec = spec if isinstance(spec, PolicySpec) else PolicySpec.parse(spec)
        if spec.shield:
            inner = self.make(spec.inner, env, seed)
            return ShieldedPolicy.from_env(env, inner, self.config_for(env))
        if spec.kind == "dmpc" and spec.architecture not in (None, "dmpc"):
            return ArchitecturePolicy.from_env(env, spec.architecture, self.config_for(env))
        if spec.kind == "dmpc":
            return DMPCPolicy.from_env(env, self.config_for(env))
        if spec.kind == "pf":
            return _resolve("pf")(env)
        if spec.kind == "random":
            return _resolve("random")(env, seed)
        return self._models[spec.text].for_env(env, spec.text)


def make_policy(
    spec: str | PolicySpec,
    env,
    solver: str = "sqp",
    seed: int = 0,
    allow_mismatch: bool = False,
    dmpc: Mapping[str, Any] | None = None,
    trust_pickle: bool = False,
):
    """The policy ``spec`` for ``env``: :class:`PolicyFactory` for one spec and one env."""
    factory = PolicyFactory([spec], [env], solver, dmpc, allow_mismatch, trust_pickle)
    return factory.make(spec, env, seed)
