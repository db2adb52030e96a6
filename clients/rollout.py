"""Episodes driven by a ``RemotePolicy``: the loops of ``envs.episodes``, with seeded noise.

Each ``/act`` carries a seed drawn from the run's ``seed``, so the candidates' noise (and
the tail's, when stochastic) repeats, and the same ``seed`` gives the same episodes.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from clients.remote import RemotePolicy
from envs import Episode, make_vector_env
from envs import run_episodes as run_env_episodes
from envs import run_vector_episodes as run_env_vector_episodes

__all__ = ["Episode", "make_vector_env", "run_episodes", "run_vector_episodes"]


def run_episodes(
    env: gym.Env,
    policy: RemotePolicy,
    episodes: int,
    seed: int = 0,
    on_episode: Callable[[Episode], None] | None = None,
) -> list[Episode]:
    """``episodes`` episodes on one env, seeded ``seed, seed + 1, ...``; one ``/act`` per step."""
    noise_seeds = np.random.default_rng(seed)
    act = lambda obs: policy.predict(obs, seed=int(noise_seeds.integers(2**31)))  # noqa: E731
    return run_env_episodes(env, act, episodes, seed, on_episode=on_episode)


def run_vector_episodes(
    envs: gym.vector.VectorEnv,
    policy: RemotePolicy,
    episodes: int,
    seed: int = 0,
    on_episode: Callable[[Episode], None] | None = None,
) -> list[Episode]:
    """``episodes`` episodes over the sub-envs, one ``/act`` per vector step for all of them."""
    noise_seeds = np.random.default_rng(seed)
    act = lambda obs: policy.predict_batch(obs, seed=int(noise_seeds.integers(2**31)))  # noqa: E731
    return run_env_vector_episodes(envs, act, episodes, seed, on_episode=on_episode)
