"""PPO learns from the env's reward alone: a small task, two fixed seeds, a wide margin.

On ``open`` (no obstacles; 200-step training episodes, random starts, the learning reward),
300k robot transitions of PPO with more updates per sample than the defaults (10 epochs of
minibatches of 512: the defaults are sized for throughput over millions of transitions)
take each seed's tracking error from random actions' (about 3 map units, the V scattering)
to a few tenths at most; measured 0.05 and 0.11 on the development machine. The threshold,
0.5, sits far from both sides, so the test fails only if learning breaks.
"""

from __future__ import annotations

import pytest

import vform_env
from baselines.train import train
from vform_eval.policies import make_policy
from vform_eval.rollout import record_episode

QUICK = {"n_epochs": 10, "batch_size": 512, "learning_rate": 1e-3}


def _error(spec: str) -> float:
    env = vform_env.parallel_env("open", max_steps=300)
    return record_episode(env, make_policy(spec, env), seed=5).metrics()["mean_pos_error"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_ppo_learns_to_track_from_the_reward_alone(tmp_path, seed):
    trained = train(
        "ppo", "open", 300_000, seed, tmp_path / "trained", n_envs=16, max_steps=200,
        hyperparameters=QUICK, progress=False, checkpoint_every=10**9,
    )  # fmt: skip
    before = _error("random")
    after = _error(f"ppo:{trained.model_path}")
    assert before > 1.5, before  # without learning, the V does not track
    assert after < 0.5 and after < before / 4, (before, after)
