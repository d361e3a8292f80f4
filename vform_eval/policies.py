"""Policies by name, as the command line spells them: ``dmpc``, ``pf``, ``random``,
``ppo:PATH``, ``sac:PATH``, ``bc:PATH``, ``dagger:PATH`` (saved models SB3's PPO loads),
``rllib:PATH`` (an RLlib run or checkpoint), ``mappo:PATH`` (a MAPPO actor of ``vform train
--algo mappo``), the alternative MPC architectures ``dmpc-jacobi``, ``dmpc-flat``, ``cmpc``
(:mod:`controllers.architectures`), and your own: ``package.module:Name`` (an importable
class or factory, called as ``Name(env)`` or ``Name(env, seed=seed)``) or a name a package
registers in the entry-point group ``vform.policies`` (:mod:`vform_model.policy`). Any of
them may end in ``+shield`` (``random+shield``, ``ppo:PATH+shield``): its commands then pass
through the DMPC's safety shield (:class:`controllers.shield.ShieldedPolicy`, a one-step
MPC safety filter: each robot's local problem with the tracking replaced by a pull toward
the policy's command, barriers, separation and bounds kept).

Every MPC architecture is of kind ``dmpc``: it takes the DMPC's options (``--solver``,
``--dmpc``, the env's length scale) and records them like the DMPC; ``PolicySpec.architecture``
says which one. ``dmpc`` itself is :class:`controllers.policy.DMPCPolicy`, the others
:class:`controllers.architectures.ArchitecturePolicy` (which also counts each step's
messages and communication rounds: :func:`controllers.architectures.traffic_of`). Your own
policies are of kind ``python``.

A shielded spec keeps its kind (``random+shield`` is of kind ``random``) and says
``shield``; the shield takes the DMPC's config like the DMPC (``--dmpc``, the env's length
scale: :meth:`PolicyFactory.config_for`, :attr:`PolicySpec.uses_dmpc`). The suffix is the
last ``+shield`` of the spec; a path may contain ``+`` (only a plain kind's ``+`` is read
as a suffix, and an unknown one is an error).

This module owns the policy names (:data:`POLICY_NAMES`, :data:`TRAINED_KINDS`), the one
parser of spec strings (:meth:`PolicySpec.parse`: nothing else in vform splits a spec),
the DMPC's config as a run or a comparison asks for it (:func:`dmpc_config`) and the
building of policies (:class:`PolicyFactory`, :func:`make_policy`). Every policy is driven
through one protocol (:class:`vform_model.policy.Policy`: ``reset()`` and
``act(observations, infos) -> actions``). :class:`PolicyFactory` builds the policies of a
run or a comparison from parsed specs, loading each saved model once and checking it
against every env it will drive. The Python API takes, beside spec strings, a class or
factory itself (``compare(policies=["dmpc", MyPolicy])``): it is named
``module:qualified_name``.

The RL baselines and the classical controllers come through one declared door,
:mod:`baselines.kinds`, whose saved kinds import their backend (torch, Ray, TorchRL) only
when a spec asks for them, so ``vform run --policy dmpc`` loads none of them.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from baselines import kinds
from controllers.architectures import ARCHITECTURES, ArchitecturePolicy
from controllers.config import DMPCConfig
from controllers.policy import DMPCPolicy
from controllers.shield import ShieldedPolicy
from vform_model.policy import ENTRY_POINT_GROUP, is_policy

__all__ = [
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
SAVED_KINDS = tuple(kinds.SAVED)
"""Every kind that takes a saved model as ``KIND:PATH``."""
_PLAIN_KINDS = ("dmpc", *kinds.PLAIN)
_VARIANTS = tuple(a for a in ARCHITECTURES if a != "dmpc")  # the other MPC architectures
PYTHON = "python"
"""The kind of a policy of your own (``package.module:Name`` or an entry point's name)."""
SHIELD_SUFFIX = "+shield"
"""Ends any spec whose commands pass through the DMPC's safety shield."""
POLICY_NAMES = (
    *_PLAIN_KINDS,
    *_VARIANTS,
    *(f"{kind}:PATH" for kind in SAVED_KINDS),
    "package.module:Name",
    f"POLICY{SHIELD_SUFFIX}",
)
"""Every policy spec, as help texts and error messages list them."""

# package.module:Name (a qualified name may hold <locals> for an object the API was given).
_DOTTED = r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*"
_TARGET = re.compile(rf"^{_DOTTED}:[A-Za-z_<][\w.<>]*$")


def _entry_point(name: str) -> str | None:
    """The ``package.module:Name`` a package registers as ``name`` in ``vform.policies``."""
    found = metadata.entry_points(group=ENTRY_POINT_GROUP, name=name)
    return next(iter(found)).value if found else None


def _import_target(spec: PolicySpec) -> Callable:
    """The class or factory ``spec.target`` names (importing its module runs its code)."""
    module, _, qualified = spec.target.partition(":")
    try:
        obj: Any = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"policy {spec.text!r}: cannot import {module} ({exc})") from None
    for part in qualified.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"policy {spec.text!r}: {module} has no {qualified}") from None
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"policy {spec.text!r}: {spec.target} is not a class or factory")
    return obj


def _takes_seed(factory: Callable) -> bool:
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):  # a builtin with no signature: called as (env)
        return False
    return any(p.name == "seed" or p.kind is p.VAR_KEYWORD for p in parameters)


@dataclass(frozen=True)
class PolicySpec:
    """A parsed policy spec.

    Attributes:
        text: The spec as given (``ppo:runs/ppo/model.zip``); the policy's name in tables.
        kind: ``dmpc`` (every MPC architecture), ``pf``, ``random``, a saved kind
            (:data:`SAVED_KINDS`) or ``python`` (your own).
        path: The saved model of a saved kind, else ``None``.
        architecture: For kind ``dmpc``, which of
            :data:`controllers.architectures.ARCHITECTURES` (``dmpc``, ``dmpc-jacobi``,
            ``dmpc-flat``, ``cmpc``); ``None`` for the other kinds.
        shield: The spec ends in ``+shield``: the policy's commands pass through the
            DMPC's safety shield (``text`` keeps the suffix, ``kind`` and ``path`` are the
            inner policy's).
        target: For kind ``python``, the ``package.module:Name`` of its class or factory
            (an entry point's value for a registered name).
        factory: For kind ``python`` given as an object to the Python API, the object
            itself (its ``text`` is then ``module:qualified_name``).
    """

    text: str
    kind: str
    path: str | None
    architecture: str | None = None
    shield: bool = False
    target: str | None = None
    factory: Callable | None = field(default=None, compare=False, repr=False)

    @classmethod
    def parse(cls, text: str | PolicySpec | Callable) -> PolicySpec:
        """The spec of ``text``: a spec string, a :class:`PolicySpec` (returned as it is) or
        a class or factory of your own (the Python API's policy objects).

        Raises a one-line ``ValueError`` for an unknown kind, a path where none belongs,
        a trained kind without one (the message lists the valid names), ``+shield`` given
        twice or another ``+`` suffix, or an object that is a built policy rather than a
        class or factory."""
        if isinstance(text, PolicySpec):
            return text
        if not isinstance(text, str):
            return cls._of(text)
        full = text.strip()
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
            target = full if _TARGET.match(full) else None if sep else _entry_point(full)
            if target is None:
                raise ValueError(f"unknown policy {text!r}; choose from {', '.join(POLICY_NAMES)}")
            return cls(full, PYTHON, None, target=target)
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

    @classmethod
    def _of(cls, obj: Callable) -> PolicySpec:
        if is_policy(obj) and not isinstance(obj, type):
            raise ValueError(
                f"policy {type(obj).__name__!r} is a built policy: give its class or a "
                "factory (a policy is built fresh for each episode's env)"
            )
        if not callable(obj):
            raise ValueError(f"policy {obj!r} is neither a spec string nor a class or factory")
        name = getattr(obj, "__qualname__", None) or type(obj).__qualname__
        text = f"{getattr(obj, '__module__', None) or type(obj).__module__}:{name}"
        return cls(text, PYTHON, None, target=text, factory=obj)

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
        self.specs = [PolicySpec.parse(s) for s in specs]
        self.dmpc_config = dmpc_config(solver, dmpc)
        self._solver, self._dmpc = solver, dict(dmpc or {})
        self._scaled: dict[float, DMPCConfig] = {}
        self._models: dict[str, Any] = {}
        self._factories: dict[str, Callable] = {}
        for spec in self.specs:
            inner = spec.inner
            if inner.trained and inner.text not in self._models:
                self._models[inner.text] = kinds.SAVED[inner.kind](
                    inner.kind, inner.path, list(envs), allow_mismatch, inner.text, trust_pickle
                )
            if inner.kind == PYTHON and inner.text not in self._factories:
                self._factories[inner.text] = inner.factory or _import_target(inner)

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
        spec = PolicySpec.parse(spec)
        if spec.shield:
            inner = self.make(spec.inner, env, seed)
            return ShieldedPolicy.from_env(env, inner, self.config_for(env))
        if spec.kind == "dmpc" and spec.architecture not in (None, "dmpc"):
            return ArchitecturePolicy.from_env(env, spec.architecture, self.config_for(env))
        if spec.kind == "dmpc":
            return DMPCPolicy.from_env(env, self.config_for(env))
        if spec.kind in kinds.PLAIN:
            return kinds.PLAIN[spec.kind](env, seed)
        if spec.kind == PYTHON:
            return self._own(spec, env, seed)
        return self._models[spec.text].for_env(env, spec.text)

    def _own(self, spec: PolicySpec, env, seed: int):
        factory = self._factories.get(spec.text) or spec.factory or _import_target(spec)
        policy = factory(env, seed=seed) if _takes_seed(factory) else factory(env)
        if not is_policy(policy):
            raise ValueError(
                f"policy {spec.text!r}: {spec.target}(env) gave a {type(policy).__name__}, "
                "which has no reset() and act(observations, infos) (vform_model.policy.Policy)"
            )
        return policy


def make_policy(
    spec: str | PolicySpec | Callable,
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
