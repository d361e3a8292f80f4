"""PettingZoo's own test package (``pettingzoo.test``) on the env, as its docs run it.

Every check PettingZoo ships that applies to a continuous, vector-observation env runs here,
on ``vform_env``'s constructors with nothing of ours in between: the AEC and parallel API
tests, both seed tests, ``max_cycles_test`` (which needs a module with ``env`` and
``parallel_env`` taking ``max_cycles``: the package ``vform_env`` is one), ``state_test``,
``render_test``, ``bombardment_test`` and ``performance_benchmark``. Two do not apply:
``test_save_obs`` is for image observations (a ``Box(0, 255)``) and ``manual_control_test``
for envs with a keyboard ``manual_control``. The registry PettingZoo 1.28 added
(``pettingzoo.make``) is checked at the end.

The suite reports what it dislikes as warnings (infinite bounds, NaNs, a state outside its
space, ...) and only fails on outright errors; a complaint is a defect here, so every test
also asserts that the suite raised none.
"""

from __future__ import annotations

import functools
import re
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import (
    api_test,
    bombardment_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    performance_benchmark,
    render_test,
    seed_test,
    state_test,
)

import vform_env

# A map with obstacles, so that the obstacle slots of observations and infos fill and empty.
SCENARIO = "cluttered"
STEPS = 60
SUITE_DIR = Path(pettingzoo.test.__file__).parent


@contextmanager
def no_complaints() -> Iterator[None]:
    """Fails if anything in ``pettingzoo/test`` warns while the block runs."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    complaints = [
        f"{Path(w.filename).name}: {w.message}"
        for w in caught
        if Path(w.filename).parent == SUITE_DIR
    ]
    assert not complaints, "pettingzoo.test complained:\n" + "\n".join(complaints)


def aec(**kwargs) -> Callable:
    return functools.partial(vform_env.env, SCENARIO, max_steps=STEPS, **kwargs)


def parallel(**kwargs) -> Callable:
    return functools.partial(vform_env.parallel_env, SCENARIO, max_steps=STEPS, **kwargs)


def test_api_test():
    with no_complaints():
        api_test(aec()(), num_cycles=STEPS)


def test_parallel_api_test():
    with no_complaints():
        parallel_api_test(parallel()(), num_cycles=STEPS)


def test_seed_tests():
    # Two envs built alike and reset with the same seed must replay the same episode,
    # infos included (compared with gymnasium's data_equivalence, dtypes and all).
    with no_complaints():
        seed_test(aec(), num_cycles=STEPS)
        parallel_seed_test(parallel(), num_cycles=STEPS)


def test_max_cycles_test():
    # Builds vform_env.parallel_env(max_cycles=4) and vform_env.env(max_cycles=4) and checks
    # that the episode lasts exactly 4 cycles in both.
    with no_complaints():
        max_cycles_test(vform_env)


def test_state_test():
    with no_complaints():
        state_test(aec()(), parallel()(), num_cycles=STEPS)
    env = parallel()()
    env.reset(seed=0)
    assert env.state_space.shape == env.state().shape
    assert np.isfinite(env.state_space.low).all() and np.isfinite(env.state_space.high).all()


def test_render_test(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # "human" opens a window without a screen
    with no_complaints():
        render_test(functools.partial(vform_env.env, SCENARIO, max_steps=STEPS))


def test_bombardment_test():
    # Random actions for 20 episodes' first cycle, each observation checked against its space.
    with no_complaints():
        bombardment_test(aec()(), cycles=20)


def test_performance_benchmark(capsys):
    # Five seconds of random stepping; it prints its rates, which are not asserted (they
    # measure the machine), only that they are positive numbers.
    performance_benchmark(aec()())
    printed = capsys.readouterr().out
    rates = [float(x) for x in re.findall(r"([0-9.eE+-]+) (?:turns|cycles) per second", printed)]
    assert len(rates) == 2 and all(np.isfinite(rate) and rate > 0 for rate in rates), printed


@pytest.mark.parametrize("env_type", ["parallel", "aec"])
@pytest.mark.parametrize("env_id", ["vform/VFormation", "vform/VFormation-v1"])
def test_registered_in_pettingzoos_registry(env_type, env_id):
    # Importing vform_env registers it; the unversioned id is the latest version. make()
    # passes max_cycles to the entry point.
    env = pettingzoo.make(env_type, env_id, max_cycles=4, scenario=SCENARIO)
    assert isinstance(env.unwrapped, vform_env.VFormationEnv)
    assert isinstance(env, pettingzoo.ParallelEnv if env_type == "parallel" else pettingzoo.AECEnv)
    env.reset(seed=0)
    steps = 0
    if env_type == "parallel":
        while env.agents:
            env.step({agent: env.action_space(agent).sample() for agent in env.agents})
            steps += 1
    else:
        for agent in env.agent_iter():
            _, _, terminated, truncated, _ = env.last()
            env.step(None if terminated or truncated else env.action_space(agent).sample())
        steps = env.unwrapped.steps
    assert steps == 4
