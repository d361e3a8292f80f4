"""``vform sweep --backend ray``: a sweep's episodes as Ray tasks, each saved as it returns.

:func:`run_episodes` sends one task per (policy, cell, seed). Each task builds its own env
and policy (:func:`vform_eval.sweep_episode.run_cell`, a saved model loaded from its path on that
worker) and returns the content of the episode's cell file, which the driver saves at once:
an interrupted Ray sweep keeps every episode that came back. Results are yielded as they
finish (with the job's index), not in order.

:mod:`vform_eval.ray_backend` (``vform compare``) takes frozen suite entries and one set
of env overrides for every job, while a sweep's overrides differ per cell and its episodes
must be saved one by one: hence this small runner of the same shape. Ray starts in this
process (``address="local"``) unless it is already initialised or ``address`` names a
running cluster, whose nodes must have vform (and any saved model's path) as here.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator, Sequence

import ray

from vform_eval.ray_backend import ray_session
from vform_eval.sweep_episode import Job, SweepSettings, run_cell

__all__ = ["run_episodes"]


def _episode(job: Job, settings: SweepSettings, allow_mismatch: bool, trust_pickle: bool) -> dict:
    """One job, where Ray runs it: the content of its cell file."""
    policy, cell, seed = job
    with warnings.catch_warnings():
        # The driver checked every model against every cell and gave its warnings once.
        warnings.simplefilter("ignore")
        return run_cell(
            settings, policy, cell, seed, allow_mismatch=allow_mismatch, trust_pickle=trust_pickle
        )


_remote_episode = ray.remote(num_cpus=1)(_episode)


def run_episodes(
    jobs: Sequence[Job],
    settings: SweepSettings,
    *,
    allow_mismatch: bool = False,
    trust_pickle: bool = False,
    address: str | None = None,
    num_cpus: int | None = None,
) -> Iterator[tuple[int, dict]]:
    """Runs ``jobs`` as Ray tasks; yields ``(index, cell file content)`` as each finishes.
    Closing the iterator early (an interrupt) cancels what is still pending.

    Raises:
        ConnectionError: No Ray cluster at ``address``.
        ray.exceptions.RayTaskError: A task failed (its traceback says where).
    """
    if not jobs:
        return
    pending: list = []
    with ray_session(address, num_cpus):
        try:
            shared = ray.put(settings)
            refs = [
                _remote_episode.remote(job, shared, allow_mismatch, trust_pickle) for job in jobs
            ]
            index = {ref: i for i, ref in enumerate(refs)}
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    yield index[ref], ray.get(ref)
        finally:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref)
