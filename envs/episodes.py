"""Running episodes: one record and one loop for the trainer's evaluation and the clients."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # only the annotations name gymnasium's types
    import gymnasium as gym


@dataclass
class Episode:
    """What one episode produced."""

    ret: float
    length: int
    goal: int = -1  # MultiGoal-v0: index of the goal reached, -1 if none
    positions: np.ndarray | None = None  # the visited observations, when kept


def summarize(
    episodes: list[Episode],
    steps: int,
    candidates: int,
    first_env_seed: int,
    time_limit: int | None,
    count_goals: bool,
) -> dict:
    """The evaluation summary of ``episodes``, keyed as ``model_format.EvalResult``'s fields:
    return mean and std, the share reaching the env's ``time_limit`` (None without one),
    and the goal visits when ``count_goals`` (MultiGoal-v0). The trainer, offline
    evaluation, the SAC baseline and the client all summarize with it."""
    returns = np.array([e.ret for e in episodes])
    return {
        "steps": steps,
        "candidates": candidates,
        "episodes": len(episodes),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "full_length": float(np.mean([e.length >= time_limit for e in episodes])) if time_limit else None,
        "first_env_seed": first_env_seed,
        "goals": goal_visits(episodes) if count_goals else None,
    }


def goal_visits(episodes: list[Episode]) -> dict[str, int]:
    """MultiGoal-v0: how many episodes ended at each goal ("0"-"3") and at none ("none")."""
    counts = Counter(e.goal for e in episodes)
    return {str(g): counts.get(g, 0) for g in range(4)} | {"none": counts.get(-1, 0)}


def run_episodes(
    env: gym.Env,
    policy: Callable[[np.ndarray], np.ndarray],
    episodes: int,
    seed: int,
    keep_observations: bool = False,
    on_episode: Callable[[Episode], None] | None = None,
) -> list[Episode]:
    """Run ``episodes`` episodes with env seeds ``seed, seed + 1, ...``; ``policy(obs) -> action``."""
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
        if on_episode:
            on_episode(results[-1])
    return results


def run_vector_episodes(
    envs: gym.vector.VectorEnv,
    policy: Callable[[np.ndarray], np.ndarray],
    episodes: int,
    seed: int,
    on_episode: Callable[[Episode], None] | None = None,
) -> list[Episode]:
    """``episodes`` episodes over the sub-envs, one ``policy(batch) -> actions`` per vector step.

    Each sub-env runs a fixed share of the episodes (as Stable-Baselines3's
    ``evaluate_policy`` does), so short episodes are not over-counted.
    """
    n = envs.num_envs
    quota = np.array([(episodes + i) // n for i in range(n)])
    done_count = np.zeros(n, dtype=int)
    returns, lengths = np.zeros(n), np.zeros(n, dtype=int)
    results: list[Episode] = []
    obs, _ = envs.reset(seed=seed)
    while (done_count < quota).any():
        obs, reward, terminated, truncated, info = envs.step(policy(obs))
        returns += reward
        lengths += 1
        for i in np.flatnonzero(terminated | truncated):
            if done_count[i] < quota[i]:
                final = info.get("final_info", {})  # the finished episode's last info
                goal = int(final["goal"][i]) if "goal" in final else -1
                results.append(Episode(float(returns[i]), int(lengths[i]), goal))
                done_count[i] += 1
                if on_episode:
                    on_episode(results[-1])
            returns[i], lengths[i] = 0.0, 0
    return results
