"""Gymnasium environments and episodes, shared by the trainer and the clients (no torch).

Importing the package registers ``MultiGoal-v0`` (the paper's four-goal toy task).
"""

import gymnasium as gym

from envs.episodes import Episode, goal_visits, run_episodes, run_vector_episodes, summarize
from envs.make import UsageError, make_env, make_vector_env
from envs.multigoal import MAX_EPISODE_STEPS

if "MultiGoal-v0" not in gym.registry:
    gym.register(id="MultiGoal-v0", entry_point="envs.multigoal:MultiGoalEnv", max_episode_steps=MAX_EPISODE_STEPS)

__all__ = [
    "Episode",
    "UsageError",
    "goal_visits",
    "make_env",
    "make_vector_env",
    "run_episodes",
    "run_vector_episodes",
    "summarize",
]
