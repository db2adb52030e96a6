"""Making and checking environments: one ``make_env`` for the trainer and the clients."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs import multigoal  # noqa: F401  (registers MultiGoal-v0)
from envs.errors import UsageError


def make_env(
    env_id: str, seed: int | None = None, render_mode: str | None = None, camera_name: str | None = None
) -> gym.Env:
    """Make a Gymnasium env and check that TRFP can drive it.

    TRFP needs a flat Box observation and a Box action space with finite bounds (the
    tanh squash maps onto them). ``seed`` seeds the action space (random exploration).
    ``camera_name`` is a MuJoCo env's camera to render from.
    """
    kwargs = {} if render_mode is None else {"render_mode": render_mode}
    if camera_name is not None:
        kwargs["camera_name"] = camera_name
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise UsageError(f"unknown or unusable env id {env_id!r} ({exc})") from None
    except (ImportError, gym.error.DependencyNotInstalled) as exc:
        raise UsageError(f"env {env_id!r} needs a package that is not installed ({exc})") from None
    except TypeError:
        raise UsageError(f"{env_id} cannot render frames (no {render_mode} render mode)") from None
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


def make_vector_env(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    """A synchronous vector env that resets finished sub-envs within the same step."""
    make_env(env_id).close()  # the same checks and errors as a single env
    return gym.make_vec(
        env_id,
        num_envs=num_envs,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )
