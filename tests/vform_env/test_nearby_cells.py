"""The range sensor's cell search (fill_nearby, from NEARBY_CELLS_FROM robots) lists exactly
the robots, in exactly the order, that testing every pair does (fill_nearby_pairs)."""

from __future__ import annotations

import numpy as np
import pytest

from vform_env.infos import NEARBY_CELLS_FROM, fill_nearby, fill_nearby_pairs


def _sense(function, measured, visible, radius, k):
    n = len(measured)
    out = (np.empty((n, k), np.int64), np.empty((n, k), bool), np.empty((n, k, 3)))
    function(measured, visible, radius, *out)
    return out


@pytest.mark.parametrize("seed", range(12))
def test_the_cell_search_equals_every_pair(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(NEARBY_CELLS_FROM, 400))
    if seed % 3 == 0:  # a lattice: many robots at equal distances (ties by index)
        measured = np.zeros((n, 3))
        measured[:, :2] = rng.integers(0, 12, size=(n, 2)).astype(float)
    elif seed % 3 == 1:  # a thin V-like line across a wide square, as a big V is
        t = rng.uniform(0, 500, n)
        measured = np.stack([t, np.abs(t - 250) + rng.normal(0, 0.5, n), rng.normal(size=n)], 1)
    else:  # a crowd
        measured = np.concatenate([rng.normal(0, 6, (n, 2)), rng.normal(size=(n, 1))], 1)
    visible = rng.random(n) > 0.1  # some removed robots: not seen, but they still sense
    radius = float(rng.choice([1.0, 2.0, 3.0, 7.5]))
    k = int(rng.integers(1, 12))
    fast = _sense(fill_nearby, measured, visible, radius, k)
    slow = _sense(fill_nearby_pairs, measured, visible, radius, k)
    for a, b in zip(fast, slow, strict=True):
        assert np.array_equal(a, b)
    assert fast[1].any()  # the cases do see robots


def test_a_big_v_sees_only_robots_within_its_sensing_radius():
    # The V of 1,001 robots: every robot sees its branch neighbours, none far away.
    import vform_env

    env = vform_env.parallel_env("open", num_robots=1001, max_steps=5)
    _, infos = env.reset(seed=0)
    index = np.stack([infos[a]["nearby_index"] for a in env.agents])
    assert (index[:, 0] >= 0).all()
    poses = np.stack([infos[a]["pose"] for a in env.agents])
    seen = index[index >= 0]
    owner = np.nonzero(index >= 0)[0]
    gaps = np.hypot(*(poses[seen, :2] - poses[owner, :2]).T)
    assert gaps.max() <= env.unwrapped.config.sensing_radius
