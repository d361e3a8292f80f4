"""vform_eval: run any policy on a scenario or a suite, record it, score it, keep it.

One code path for every policy, the DMPC included: :func:`vform_eval.rollout.record_episode`
drives an episode and returns an :class:`vform_eval.record.EpisodeRecord` of plain arrays,
which scores itself (:meth:`~vform_eval.record.EpisodeRecord.metrics`); run folders
(:mod:`vform_eval.run_folder`, written safely by :mod:`vform_eval.safe_output`), the paper's
tables (:mod:`vform_eval.tables`), figures (:mod:`vform_eval.plots`), videos
(:mod:`vform_eval.video`) and comparisons (:mod:`vform_eval.compare`, with
:mod:`vform_eval.stats` and :mod:`vform_eval.compare_report`) are built from records.
Policies are named by :mod:`vform_eval.policies`.
"""

from vform_eval.policies import PolicySpec, make_policy
from vform_eval.record import EpisodeRecord, RunFormatError
from vform_eval.rollout import Policy, record_episode

__all__ = [
    "EpisodeRecord",
    "Policy",
    "PolicySpec",
    "RunFormatError",
    "make_policy",
    "record_episode",
]
