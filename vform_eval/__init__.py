"""vform_eval: run any policy on a scenario or a suite, record it, score it, keep it.

One code path for every policy, the DMPC included. What each module owns:

* :mod:`vform_eval.rollout` — :func:`~vform_eval.rollout.record_episode`, which drives any
  policy (the protocol :class:`~vform_model.policy.Policy`, on the model floor: ``reset()``,
  ``act(observations, infos)``) through an episode and returns its record;
* :mod:`vform_eval.run_settings` — :class:`~vform_eval.run_settings.RunSettings`, what
  ``compare`` and ``sweep`` share;
* :mod:`vform_eval.record` — :class:`~vform_eval.record.EpisodeRecord`, an episode as plain
  arrays (what ``run.npz`` stores), which scores itself
  (:meth:`~vform_eval.record.EpisodeRecord.metrics`) with the formulas of
  :mod:`vform_eval.metrics`;
* :mod:`vform_eval.run_folder` — run folders (``vform run`` / ``vform report``), written
  safely by :mod:`vform_eval.safe_output` (which run folders may be replaced, and how),
  over the path checks of :mod:`vform_io.paths`;
* :mod:`vform_eval.tables`, :mod:`vform_eval.plots`, :mod:`vform_eval.video` — the paper's
  tables, the figures, the videos, all from records;
* :mod:`vform_eval.policies` — policies by spec (``dmpc``, ``pf``, ``random``,
  ``ppo:PATH``, ``sac:PATH``): the one spec parser and the factory;
* :mod:`vform_eval.compare` — ``vform compare``, with :mod:`vform_eval.stats` (rows and
  confidence intervals) and :mod:`vform_eval.compare_report` (``comparison.md``).

Nothing here imports :mod:`baselines`: the policy registry names the RL and classical
baselines by module and imports them when a spec asks for one.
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
