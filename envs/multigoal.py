"""The paper's toy multigoal task (Sec. 5.1), after soft Q-learning's ``MultiGoal``.

A 2-D point starts near the origin; four goals of equal reward sit at (+-5, 0) and
(0, +-5). The action is a velocity in [-1, 1]^2 and ``s' = clip(s + a, [-7, 7]^2)``. The
reward is ``-30 |a|^2 - min_g |s' - g|^2``, plus 10 when ``s'`` is within 1 of a goal,
which ends the episode. Episodes are cut at 50 steps.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

GOALS = np.array([[5.0, 0.0], [-5.0, 0.0], [0.0, 5.0], [0.0, -5.0]])
BOUND = 7.0
ACTION_COST = 30.0
GOAL_REWARD = 10.0
GOAL_RADIUS = 1.0
START_STD = 0.1
MAX_EPISODE_STEPS = 50


class MultiGoalEnv(gym.Env):
    """Four equally rewarded goals: a policy that covers them all is multimodal."""

    metadata = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Box(-BOUND, BOUND, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._position = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start at N(0, 0.1^2 I)."""
        super().reset(seed=seed)
        self._position = self.np_random.normal(0.0, START_STD, size=2)
        return self._position.astype(np.float32), {}

    def step(self, action):
        """Move by the clipped velocity; the info names the goal reached, if any."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._position = np.clip(self._position + action, -BOUND, BOUND)
        distances = np.linalg.norm(GOALS - self._position, axis=1)
        nearest = int(np.argmin(distances))
        reward = -ACTION_COST * float(action @ action) - float(distances[nearest] ** 2)
        reached = bool(distances[nearest] < GOAL_RADIUS)
        if reached:
            reward += GOAL_REWARD
        info = {"goal": nearest if reached else -1}
        return self._position.astype(np.float32), reward, reached, False, info


if "MultiGoal-v0" not in gym.registry:  # on import, so that gym.make finds it
    gym.register(id="MultiGoal-v0", entry_point="envs.multigoal:MultiGoalEnv", max_episode_steps=MAX_EPISODE_STEPS)
