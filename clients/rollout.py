"""Running Gymnasium episodes with a ``RemotePolicy``: one env, or a vector env."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from clients.remote import RemotePolicy


@dataclass
class EpisodeResult:
    """Return and length of one episode; ``goal`` is the MultiGoal-v0 goal reached (-1: none)."""

    ret: float
    length: int
    goal: int = -1


def run_episodes(
    env: gym.Env,
    policy: RemotePolicy,
    episodes: int,
    seed: int = 0,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """``episodes`` episodes on one env, seeded ``seed, seed + 1, ...``; one ``/act`` per step.

    Each ``/act`` carries a seed drawn from ``seed`` too, so the candidates' noise (and the
    tail's, when stochastic) repeats and the same ``seed`` gives the same episodes.
    """
    results = []
    noise_seeds = np.random.default_rng(seed)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        result, done = EpisodeResult(0.0, 0), False
        while not done:
            action = policy.predict(obs, seed=int(noise_seeds.integers(2**31)))
            obs, reward, terminated, truncated, info = env.step(action)
            result.ret += float(reward)
            result.length += 1
            result.goal = int(info.get("goal", result.goal))
            done = terminated or truncated
        results.append(result)
        if on_episode:
            on_episode(result)
    return results


def make_vector_env(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    """A synchronous vector env that resets finished sub-envs within the same step."""
    return gym.make_vec(
        env_id,
        num_envs=num_envs,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )


def run_vector_episodes(
    envs: gym.vector.VectorEnv,
    policy: RemotePolicy,
    episodes: int,
    seed: int = 0,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """``episodes`` episodes over the sub-envs, one ``/act`` per vector step for all of them.

    Each sub-env runs a fixed share of the episodes (as Stable-Baselines3's
    ``evaluate_policy`` does), so short episodes are not over-counted.
    """
    n = envs.num_envs
    quota = np.array([(episodes + i) // n for i in range(n)])
    done_count = np.zeros(n, dtype=int)
    returns, lengths = np.zeros(n), np.zeros(n, dtype=int)
    results: list[EpisodeResult] = []
    obs, _ = envs.reset(seed=seed)
    noise_seeds = np.random.default_rng(seed)  # as in run_episodes: the same seed, the same episodes
    while (done_count < quota).any():
        actions = policy.predict_batch(obs, seed=int(noise_seeds.integers(2**31)))
        obs, reward, terminated, truncated, info = envs.step(actions)
        returns += reward
        lengths += 1
        for i in np.flatnonzero(terminated | truncated):
            if done_count[i] < quota[i]:
                final = info.get("final_info", {})  # the finished episode's last info
                goal = int(final["goal"][i]) if "goal" in final else -1
                result = EpisodeResult(float(returns[i]), int(lengths[i]), goal)
                results.append(result)
                done_count[i] += 1
                if on_episode:
                    on_episode(result)
            returns[i], lengths[i] = 0.0, 0
    return results
