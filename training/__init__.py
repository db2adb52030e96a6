"""TRFP: Truncated Rectified Flow Policy, trained with PyTorch.

Importing the package registers ``MultiGoal-v0`` with Gymnasium.
"""

import gymnasium as gym

from training.multigoal import MAX_EPISODE_STEPS

if "MultiGoal-v0" not in gym.registry:
    gym.register(
        id="MultiGoal-v0",
        entry_point="training.multigoal:MultiGoalEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )
