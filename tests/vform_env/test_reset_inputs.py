"""Calls out of order or with bad arguments are one clear error, never an AttributeError or
a silent acceptance: ``state()``/``render()`` before ``reset()``, the vector env's seeds,
options, masked actions and sizes."""

from __future__ import annotations

import numpy as np
import pytest

import vform_env
from vform_env.vector import MAX_NUM_ENVS, VectorVFormationEnv


def test_state_and_render_before_reset_say_so():
    env = vform_env.parallel_env("open", render_mode="rgb_array")
    for call in (env.state, env.render):
        with pytest.raises(RuntimeError, match=r"called before reset\(\)"):
            call()
    env.reset(seed=0)
    assert env.state().shape == env.state_space.shape


@pytest.fixture(scope="module")
def vector():
    return VectorVFormationEnv("open", num_envs=2)


@pytest.mark.parametrize(
    ("seed", "message"),
    [
        (1.5, "an int, a sequence of 2 ints or None"),
        (True, "an int, a sequence of 2 ints or None"),
        ("3", "got str '3'"),
        (-1, "seed -1 is out of range"),
        (2**63 - 1, "for env 1: seed 9223372036854775808 is out of range"),
        ([0, -5], "for env 1: seed -5 is out of range"),
        ([0, 1.5], "for env 1: a seed is an int"),
        ([0, True], "for env 1: a seed is an int"),
        ([0], "needs 2 seeds"),
    ],
)
def test_a_bad_vector_seed_is_one_line(vector, seed, message):
    with pytest.raises(ValueError) as caught:
        vector.reset(seed=seed)
    text = str(caught.value)
    assert message in text and "\n" not in text, text


def test_good_vector_seeds_are_taken(vector):
    first, _ = vector.reset(seed=3)
    again, _ = vector.reset(seed=[3, 4])
    np.testing.assert_array_equal(first, again)
    vector.reset(seed=np.int64(2))
    vector.reset(seed=[None, 7])


@pytest.mark.parametrize("options", [{"start_time": 1.0}, "bogus"])
def test_vector_reset_options_are_refused(vector, options):
    with pytest.raises(ValueError, match=r"no reset options|must be None"):
        vector.reset(seed=0, options=options)
    vector.reset(seed=0, options={})


def test_a_masked_action_array_is_refused(vector):
    vector.reset(seed=0)
    actions = np.ma.masked_array(np.zeros((2, 5, 3), np.float32), mask=True)
    with pytest.raises(ValueError, match="masked array"):
        vector.step(actions)


@pytest.mark.parametrize("num_envs", [0, MAX_NUM_ENVS + 1, 10**6])
def test_num_envs_out_of_range_is_refused_before_building(num_envs):
    with pytest.raises(ValueError, match=f"num_envs must be in \\[1, {MAX_NUM_ENVS:,}\\]"):
        VectorVFormationEnv("open", num_envs=num_envs)
