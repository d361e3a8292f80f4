"""PolicyStats: running statistics in constant memory, equal to numpy's over the samples."""

from __future__ import annotations

import math
import sys
from types import FunctionType, MethodType, ModuleType

import numpy as np
import pytest

import vform_env
from controllers.dmpc import StepReport
from controllers.policy import DMPCPolicy
from controllers.sqp import STATUS_NAMES
from controllers.stats import PolicyStats, RunningStats
from vform_eval.metrics import solver_metrics

# These compare our running arithmetic with numpy's over the same samples: both are exact
# up to rounding, so 1e-9 relative is generous and any real slip (a wrong count, ddof=1,
# a lost batch) is orders of magnitude larger.
REL = 1e-9


def deep_size(obj, seen=None) -> int:
    """Bytes held by ``obj`` and everything it references (arrays by their buffers); code
    and classes are shared, not held, and are skipped."""
    seen = set() if seen is None else seen
    if isinstance(obj, (int, float, str, bytes, type(None))):
        return sys.getsizeof(obj)  # every reference: small ints and strings are shared
    if id(obj) in seen or isinstance(obj, (type, ModuleType, FunctionType, MethodType)):
        return 0
    seen.add(id(obj))
    if callable(obj) and not hasattr(obj, "__dict__"):
        return 0
    size = sys.getsizeof(obj)
    if isinstance(obj, np.ndarray):
        return size + (obj.nbytes if obj.base is not None else 0)
    if isinstance(obj, dict):
        return size + sum(deep_size(k, seen) + deep_size(v, seen) for k, v in obj.items())
    if isinstance(obj, (list, tuple, set, frozenset)):
        return size + sum(deep_size(v, seen) for v in obj)
    if hasattr(obj, "__dict__"):
        size += deep_size(vars(obj), seen)
    for slot in getattr(type(obj), "__slots__", ()):
        if hasattr(obj, slot):
            size += deep_size(getattr(obj, slot), seen)
    return size


def containers(obj, seen=None):
    """Every dict, list, tuple and set reachable from ``obj``'s attributes (not the
    attribute dicts themselves, whose keys are the class's fields)."""
    seen = set() if seen is None else seen
    if id(obj) in seen or isinstance(obj, (type, ModuleType, FunctionType, np.ndarray)):
        return
    seen.add(id(obj))
    if isinstance(obj, dict):
        yield obj
        for value in obj.values():
            yield from containers(value, seen)
    elif isinstance(obj, (list, tuple, set, frozenset)):
        yield obj
        for value in obj:
            yield from containers(value, seen)
    elif hasattr(obj, "__dict__"):  # an object's attributes, not a container it grows
        for value in vars(obj).values():
            yield from containers(value, seen)


@pytest.mark.parametrize("offset", [0.0, 1.0])
def test_running_stats_equal_numpy(offset):
    # Solve times of ~2e-5 s, and the same on an offset of 1 s: there E[x^2] - E[x]^2 would
    # keep only ~6 digits of the variance, and fail the 1e-9 below.
    rng = np.random.default_rng(int(offset))
    samples = offset + rng.lognormal(-11.0, 0.5, 4000)
    stats = RunningStats()
    k = 0
    for size in rng.integers(0, 9, 700):  # single values and batches, empty ones too
        if size == 1:
            stats.add(samples[k])
        else:
            stats.add_many(samples[k : k + size])
        k += size
    seen = samples[:k]
    assert stats.count == seen.size
    assert stats.mean == pytest.approx(seen.mean(), rel=REL)
    assert stats.std == pytest.approx(seen.std(), rel=REL)
    assert (stats.min, stats.max) == (seen.min(), seen.max())
    assert RunningStats().as_dict()["count"] == 0 and math.isnan(RunningStats().std)


def fake_report(rng, step, n=5):
    status = [STATUS_NAMES[(step + i) % 4] for i in range(n)]
    if step % 7 == 0:  # a fresh error message every time: free text must not grow the stats
        status[step % n] = f"error: failure number {step:06d}"
    return StepReport(
        commands=np.zeros((n, 3)),
        predictions=np.zeros((n, 6, 3)),
        solve_time=rng.lognormal(-11.0, 0.6, n),
        iterations=rng.integers(1, 6, n),
        status=tuple(status),
        outcome=tuple("shifted" if s.startswith("error") else "solved" for s in status),
        cost=np.zeros(n),
        cycle_time=float(rng.lognormal(-7.0, 0.3)),
    )


def test_policy_stats_are_table_3_of_the_steps_and_stay_the_same_size():
    rng = np.random.default_rng(0)
    stats = PolicyStats()
    reports, sizes = [], {}
    for step in range(6000):
        report = fake_report(rng, step)
        stats.record(report)
        reports.append(report)
        if step + 1 in (100, 6000):
            sizes[step + 1] = deep_size(stats)
    assert sizes[100] == sizes[6000], sizes  # nothing per step is kept
    assert all(len(c) <= len(STATUS_NAMES) + 1 for c in containers(stats))
    solve = np.array([r.solve_time for r in reports])
    cycle = np.array([r.cycle_time for r in reports])
    expected = solver_metrics(solve, cycle)
    table3 = stats.table3()
    assert table3["peak_step"] == expected["peak_step"]
    for key, value in expected.items():
        assert table3[key] == pytest.approx(value, rel=REL), key
    iterations = np.array([r.iterations for r in reports])
    assert stats.iterations.mean == pytest.approx(iterations.mean(), rel=REL)
    assert stats.iterations.max == iterations.max()
    errors = [(k, i, s) for k, r in enumerate(reports) for i, s in enumerate(r.status)]
    errors = [e for e in errors if e[2].startswith("error")]
    assert stats.status["error"] == len(errors) == stats.fallbacks["shifted"]
    assert stats.last_error == errors[-1]
    counted = {name: sum(s == name for r in reports for s in r.status) for name in STATUS_NAMES}
    assert {k: v for k, v in stats.status.items() if k != "error"} == {
        k: v for k, v in counted.items() if v
    }
    assert stats.steps == 6000


def test_peak_step_is_the_first_of_equal_peaks_like_argmax():
    stats = PolicyStats()
    for step, value in enumerate([1.0, 3.0, 2.0, 3.0]):
        report = fake_report(np.random.default_rng(step), step)
        stats.record(
            StepReport(**{**vars(report), "solve_time": np.full(5, value), "status": ("",) * 5})
        )
    assert (stats.peak_mean_solve_time, stats.peak_step) == (3.0, 1)
    assert stats.status == {"other": 20}
    with pytest.raises(ValueError, match="no step"):
        PolicyStats().table3()


def test_a_never_reset_policy_holds_constant_memory():
    # Many act() calls without reset (a robot that runs for days): the whole policy, stats,
    # message bus and plans included, holds the same bytes after 30 steps as after 400.
    env = vform_env.parallel_env("open", max_steps=10**6)
    policy = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    policy.reset()
    solve_times, sizes = [], {}
    for step in range(1, 401):
        observations, *_, infos = env.step(policy.act(observations, infos))
        solve_times.append(policy.last_report.solve_time)
        if step in (30, 400):
            sizes[step] = deep_size(policy)
    assert sizes[30] == sizes[400], sizes
    assert all(len(c) <= len(STATUS_NAMES) + 1 for c in containers(policy.stats))
    solve = np.array(solve_times)
    assert policy.stats.solve_time.mean == pytest.approx(solve.mean(), rel=REL)
    assert policy.stats.solve_time.std == pytest.approx(solve.std(), rel=REL)
    assert policy.stats.solve_time.max == solve.max()


def test_the_old_list_based_stats_would_fail_the_size_check():
    # The control for the size checks: a stats object that keeps one record per step grows.
    class Growing(PolicyStats):
        def record(self, report: StepReport) -> None:
            super().record(report)
            self.__dict__.setdefault("history", []).append(report.solve_time)

    rng = np.random.default_rng(1)
    stats = Growing()
    stats.record(fake_report(rng, 0))
    before = deep_size(stats)
    for step in range(1, 50):
        stats.record(fake_report(rng, step))
    assert deep_size(stats) > before
