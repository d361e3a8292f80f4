"""The baselines the DMPC is compared with, scored by the same code (:mod:`vform_eval`).

What each module holds:

* :mod:`baselines.sb3` — the RL adapters: the PettingZoo env as an SB3 ``VecEnv`` with a
  slot per robot (one shared policy), and :class:`~baselines.sb3.SB3Policy`, a saved model
  as a :class:`vform_model.policy.Policy`;
* :mod:`baselines.train` (``vform train``), with :mod:`baselines.training_envs` (the
  training envs) and :mod:`baselines.hyperparameters` (defaults and checks) — training;
* :mod:`baselines.provenance` — the check that a trained model meets the env it is asked to
  drive (its ``train.json`` env options against the env's);
* :mod:`baselines.gym_follower` — the gymnasium view: one learner drives one follower, the
  DMPC the rest;
* :mod:`baselines.classic` — the classical controllers (potential field, random).

The evaluation (:mod:`vform_eval.policies`) reaches them through one declared door,
:mod:`baselines.kinds`, whose saved kinds import their backend (torch, Ray, TorchRL) only
when a policy spec asks for one. Importing the package registers the gymnasium view
:data:`FOLLOWER_ENV_ID` (:class:`baselines.gym_follower.FollowerEnv`); the registration is
by name, so nothing heavy is imported here, and it is skipped when the id is already
registered.
"""

import gymnasium

__all__ = ["FOLLOWER_ENV_ID"]

FOLLOWER_ENV_ID = "vform/Follower-v0"

if FOLLOWER_ENV_ID not in gymnasium.registry:
    gymnasium.register(FOLLOWER_ENV_ID, entry_point="baselines.gym_follower:FollowerEnv")
