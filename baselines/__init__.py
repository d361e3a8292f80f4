"""RL baselines and classical controllers, scored with the same code as the DMPC.

Importing the package registers the gymnasium view :data:`FOLLOWER_ENV_ID`
(:class:`baselines.gym_follower.FollowerEnv`); the registration is by name, so nothing
heavy is imported here, and it is skipped when the id is already registered.
"""

import gymnasium

__all__ = ["FOLLOWER_ENV_ID"]

FOLLOWER_ENV_ID = "vform/Follower-v0"

if FOLLOWER_ENV_ID not in gymnasium.registry:
    gymnasium.register(FOLLOWER_ENV_ID, entry_point="baselines.gym_follower:FollowerEnv")
