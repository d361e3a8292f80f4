"""Policies by name, as the command line spells them: ``dmpc``, ``pf``, ``random``,
``ppo:PATH``, ``sac:PATH``."""

from __future__ import annotations

from baselines.classic import PotentialFieldPolicy, RandomPolicy
from controllers.config import DMPCConfig
from controllers.policy import DMPCPolicy

__all__ = ["POLICY_NAMES", "make_policy"]

POLICY_NAMES = ("dmpc", "pf", "random", "ppo:PATH", "sac:PATH")


def make_policy(spec: str, env, solver: str = "sqp", seed: int = 0):
    """Builds the policy ``spec`` for ``env``.

    Args:
        spec: ``dmpc``, ``pf``, ``random``, or ``ppo:PATH`` / ``sac:PATH`` (a saved model).
        env: The env it will drive.
        solver: DMPC backend: ``sqp``, ``slsqp`` or ``slsqp-fd``.
        seed: Seed of the random policy.

    Raises:
        ValueError: Unknown policy or solver (the message lists the valid ones).
    """
    kind, _, path = spec.partition(":")
    if path and kind in ("dmpc", "pf", "random"):
        raise ValueError(f"policy {spec!r}: {kind} takes no path (only ppo:PATH / sac:PATH do)")
    if kind == "dmpc":
        return DMPCPolicy.from_env(env, DMPCConfig(solver=solver))
    if kind == "pf":
        return PotentialFieldPolicy(env)
    if kind == "random":
        return RandomPolicy(env, seed)
    if kind in ("ppo", "sac"):
        if not path:
            raise ValueError(f"policy {spec!r}: give the saved model as {kind}:PATH")
        from baselines.sb3 import SB3Policy  # the `rl` extra: torch is imported only here

        return SB3Policy.load(kind, path, env)
    raise ValueError(f"unknown policy {spec!r}; choose from {', '.join(POLICY_NAMES)}")
