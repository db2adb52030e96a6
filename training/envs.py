"""Making and checking environments, and running evaluation episodes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import training  # noqa: F401  (registers MultiGoal-v0)


class UsageError(Exception):
    """A mistake in what the user asked for; the CLI prints it on one line, exit code 2."""


def make_env(env_id: str, seed: int | None = None) -> gym.Env:
    """Make a Gymnasium env and check that TRFP can drive it.

    TRFP needs a flat Box observation and a Box action space with finite bounds (the
    tanh squash maps onto them).
    """
    try:
        env = gym.make(env_id)
    except gym.error.Error as exc:
        raise UsageError(f"unknown or unusable env id {env_id!r} ({exc})") from None
    except ImportError as exc:
        raise UsageError(f"env {env_id!r} needs a package that is not installed ({exc})") from None
    if not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise UsageError(
            f"{env_id} has a {type(env.action_space).__name__} action space; TRFP needs a continuous Box action space"
        )
    if not (np.all(np.isfinite(env.action_space.low)) and np.all(np.isfinite(env.action_space.high))):
        env.close()
        raise UsageError(f"{env_id}'s action bounds are not finite; TRFP squashes actions into them")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise UsageError(f"{env_id} needs a flat Box observation space, it has {env.observation_space}")
    if seed is not None:
        env.action_space.seed(seed)
    return env


@dataclass
class Episode:
    """What one evaluation episode produced."""

    ret: float
    length: int
    goal: int = -1  # MultiGoal-v0: index of the goal reached, -1 if none
    positions: np.ndarray | None = None  # the visited observations


def run_episodes(
    env: gym.Env,
    policy: Callable[[np.ndarray], np.ndarray],
    episodes: int,
    seed: int,
    keep_observations: bool = False,
) -> list[Episode]:
    """Run ``episodes`` episodes with seeds ``seed, seed + 1, ...``."""
    results = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        visited = [obs]
        total, length, goal, done = 0.0, 0, -1, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total += float(reward)
            length += 1
            goal = int(info.get("goal", goal))
            done = terminated or truncated
            if keep_observations:
                visited.append(obs)
        results.append(Episode(total, length, goal, np.array(visited) if keep_observations else None))
    return results
