"""Running solver statistics of a DMPC controller, in constant memory.

A controller that is never reset (a robot driving for days, a 10^5-step soak) must not
keep one record per step: :class:`PolicyStats` keeps counts, Welford means and variances,
maxima and the paper's Table 3 peak instead. The per-step arrays an evaluation records
come from :class:`controllers.dmpc.StepReport` (``DMPCPolicy.last_report``), not from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controllers.dmpc import StepReport
from controllers.sqp import STATUS_NAMES

__all__ = ["PolicyStats", "RunningStats"]


@dataclass
class RunningStats:
    """Count, mean, population standard deviation, minimum and maximum of a stream.

    Welford's update for single values and Chan et al.'s pairwise merge for batches keep
    the variance accurate where the textbook ``E[x^2] - E[x]^2`` cancels catastrophically
    (solve times are ~1e-5 s with a spread of ~1e-5 s).

    Attributes:
        count: Samples seen.
        mean: Their mean (0 before the first).
        m2: Sum of squared deviations from the mean.
        min: Smallest sample (``inf`` before the first).
        max: Largest sample (``-inf`` before the first).
    """

    count: int = 0
    mean: float = 0.0
    m2: float = 0.0
    min: float = math.inf
    max: float = -math.inf

    def add(self, value: float) -> None:
        """Adds one sample."""
        value = float(value)
        self.count += 1
        delta = value - self.mean
        self.mean += delta / self.count
        self.m2 += delta * (value - self.mean)
        self.min = min(self.min, value)
        self.max = max(self.max, value)

    def add_many(self, values: np.ndarray) -> float:
        """Adds a batch of samples (one step's per-robot values) in one merge; returns the
        batch's mean (NaN for an empty batch)."""
        # Python floats, not numpy reductions: for a team's handful of values each numpy
        # call costs more (~1-3 us) than the whole loop, and this runs every control step.
        batch = np.ravel(values).tolist()
        n = len(batch)
        if n == 0:
            return math.nan
        batch_mean = sum(batch) / n
        batch_m2 = sum([(v - batch_mean) * (v - batch_mean) for v in batch])
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.m2 += batch_m2 + delta * delta * self.count * n / total
        self.count = total
        self.min = min(self.min, min(batch))
        self.max = max(self.max, max(batch))
        return batch_mean

    @property
    def variance(self) -> float:
        """Population variance (``ddof=0``, numpy's default; NaN before the first sample)."""
        return self.m2 / self.count if self.count else math.nan

    @property
    def std(self) -> float:
        """Population standard deviation (what ``np.std`` and Table 3 report)."""
        return math.sqrt(max(self.variance, 0.0)) if self.count else math.nan

    def as_dict(self) -> dict[str, float | int]:
        return {
            "count": self.count,
            "mean": self.mean if self.count else math.nan,
            "std": self.std,
            "min": self.min if self.count else math.nan,
            "max": self.max if self.count else math.nan,
        }


# Status keys are the solver's fixed names; "error: <message>" is counted as "error" (the
# messages are free text, so keying on them would let the dict grow without bound) and the
# latest message is kept in ``last_error``; any other status of an injected solver counts as
# "other", for the same reason.
_STATUS_KEYS = frozenset(STATUS_NAMES)


@dataclass
class PolicyStats:
    """Solver statistics since the last ``reset``, in memory independent of the step count.

    Attributes:
        steps: Control steps recorded.
        solve_time: Solver seconds over every robot and step (Table 3 mean / max / std).
        iterations: SQP iterations over every robot and step.
        cycle_time: Seconds of the whole DMPC cycle, per step.
        peak_mean_solve_time: Largest mean over robots of one step's solve times [s].
        peak_step: The 0-based step of that peak (the first one on ties; -1 before any).
        status: Count of each solver status (``STATUS_NAMES``) over every robot and step;
            every ``"error: ..."`` status counts as ``"error"``, any other as ``"other"``.
        last_error: ``(step, robot index, status)`` of the latest error, or ``None``.
        fallbacks: Count of ``"shifted"`` and ``"stopped"`` outcomes, all robots.
    """

    steps: int = 0
    solve_time: RunningStats = field(default_factory=RunningStats)
    iterations: RunningStats = field(default_factory=RunningStats)
    cycle_time: RunningStats = field(default_factory=RunningStats)
    peak_mean_solve_time: float = -math.inf
    peak_step: int = -1
    status: dict[str, int] = field(default_factory=dict)
    last_error: tuple[int, int, str] | None = None
    fallbacks: dict[str, int] = field(default_factory=lambda: {"shifted": 0, "stopped": 0})

    def record(self, report: StepReport) -> None:
        """Folds one cycle's report in."""
        step_mean = self.solve_time.add_many(report.solve_time)
        self.iterations.add_many(report.iterations)
        self.cycle_time.add(report.cycle_time)
        if step_mean > self.peak_mean_solve_time:  # strict: np.argmax keeps the first peak
            self.peak_mean_solve_time, self.peak_step = step_mean, self.steps
        for robot, status in enumerate(report.status):
            if status in _STATUS_KEYS:
                key = status
            else:
                key = "error" if status.startswith("error") else "other"
            if key == "error":
                self.last_error = (self.steps, robot, status)
            self.status[key] = self.status.get(key, 0) + 1
        for outcome in report.outcome:
            if outcome in self.fallbacks:
                self.fallbacks[outcome] += 1
        self.steps += 1

    def table3(self) -> dict[str, float | int]:
        """The paper's Table 3 over the recorded steps, keyed like
        :func:`vform_eval.metrics.solver_metrics` (which computes it from the per-step arrays)."""
        if not self.steps:
            raise ValueError("PolicyStats.table3: no step recorded yet")
        return {
            "mean_solve_s": self.solve_time.mean,
            "max_solve_s": self.solve_time.max,
            "std_solve_s": self.solve_time.std,
            "peak_mean_solve_s": self.peak_mean_solve_time,
            "peak_step": self.peak_step,
            "mean_cycle_s": self.cycle_time.mean,
        }
