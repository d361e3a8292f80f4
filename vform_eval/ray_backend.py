"""``vform compare --backend ray``: the comparison's episodes as Ray tasks.

:func:`run_episodes` sends one task per (entry, policy, episode). Each task builds its own
env from the frozen entry (:func:`vform_eval.compare.entry_env`, the hash checked again
where it runs) and its policy from the spec (:class:`vform_eval.policies.PolicyFactory`,
a saved model loaded from its path on that worker), and runs
:func:`vform_eval.compare.run_episode` with the seed the in-process backend uses, so each
row is the one the in-process backend computes (its timings apart: they are the worker's).
Results come back in the order the jobs were given; only episode 0's record, which the
comparison draws, travels back.

Ray starts in this process (``ray.init(address="local", num_cpus=...,
include_dashboard=False)``) unless it is already initialised or ``address`` names a running
cluster (``"auto"``, ``HOST:PORT``), whose nodes must have vform, and any saved model's path,
as here.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import ray
from tqdm import tqdm

from vform_env.suites import SuiteEntry
from vform_eval.compare import entry_env, run_episode
from vform_eval.policies import PolicyFactory, PolicySpec
from vform_eval.record import EpisodeRecord

__all__ = ["run_episodes"]

Job = tuple[SuiteEntry, str, int]
"""An episode to run: the entry, the policy spec, the episode index ``k``."""


def _episode(job: Job, settings: Mapping[str, Any]) -> tuple[dict, EpisodeRecord | None]:
    """One job, where Ray runs it: ``(row, record of episode 0 or None)``."""
    entry, text, k = job
    spec = PolicySpec.parse(text)
    with warnings.catch_warnings():
        # The driver checked every model against every entry and gave its warnings once.
        warnings.simplefilter("ignore")
        env = entry_env(entry, settings["max_steps"], settings["overrides"])
        factory = PolicyFactory(
            [spec],
            [env],
            settings["solver"],
            settings["dmpc"],
            settings["allow_mismatch"],
            settings["trust_pickle"],
        )
    try:
        row, record = run_episode(entry, env, factory, spec, k)
    finally:
        env.close()
    return row, record if k == 0 else None


_remote_episode = ray.remote(num_cpus=1)(_episode)


def run_episodes(
    jobs: Sequence[Job],
    *,
    max_steps: int | None = None,
    overrides: dict | None = None,
    solver: str = "sqp",
    dmpc: dict | None = None,
    allow_mismatch: bool = False,
    trust_pickle: bool = False,
    address: str | None = None,
    num_cpus: int | None = None,
    progress: bool = False,
) -> list[tuple[dict, EpisodeRecord | None]]:
    """Runs ``jobs`` as Ray tasks; returns ``(row, record)`` per job, in order (``record``
    only for episode 0). The settings are :func:`vform_eval.compare.compare`'s.

    Raises:
        ConnectionError: No Ray cluster at ``address``.
        ray.exceptions.RayTaskError: A task failed (its traceback says where).
    """
    settings = {
        "max_steps": max_steps,
        "overrides": dict(overrides or {}),
        "solver": solver,
        "dmpc": dict(dmpc or {}),
        "allow_mismatch": bool(allow_mismatch),
        "trust_pickle": bool(trust_pickle),
    }
    with ray_session(address, num_cpus):
        shared = ray.put(settings)
        refs = [_remote_episode.remote(job, shared) for job in jobs]
        bar = tqdm(total=len(refs), disable=not progress, unit="ep", desc="episodes (ray)")
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            bar.update(len(done))
        bar.close()
        return ray.get(refs)


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[None]:
    """Ray for the block: the caller's if it is running (left running), else the cluster at
    ``address``, else a local Ray of this process's own (shut down on the way out).

    Raises:
        ConnectionError: No Ray cluster at ``address``.
    """
    if ray.is_initialized():
        yield
        return
    if address is not None:
        ray.init(address=address, logging_level=logging.ERROR)
    else:
        # "local": a Ray of this process's own, never a cluster that RAY_ADDRESS or a
        # `ray start` left in /tmp/ray names (address=None would join it, even dead).
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            logging_level=logging.ERROR,
        )
    try:
        yield
    finally:
        ray.shutdown()
