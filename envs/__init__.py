"""Gymnasium environments and episodes, shared by the trainer and the clients (no torch).

``envs.UsageError`` imports nothing else; the other names import gymnasium on first use,
so a module that only raises ``UsageError`` (export, sweep) runs without it. Importing
``envs.make`` (what ``make_env`` comes from) or ``envs.multigoal`` registers
``MultiGoal-v0`` (the paper's four-goal toy task).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from envs.errors import UsageError

if TYPE_CHECKING:
    from envs.episodes import Episode, goal_visits, run_episodes, run_vector_episodes, summarize
    from envs.make import make_env, make_vector_env

# name -> the submodule that defines it, imported when the name is first read
_LAZY = {
    "Episode": "envs.episodes",
    "goal_visits": "envs.episodes",
    "run_episodes": "envs.episodes",
    "run_vector_episodes": "envs.episodes",
    "summarize": "envs.episodes",
    "make_env": "envs.make",
    "make_vector_env": "envs.make",
}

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


def __getattr__(name: str) -> Any:
    """The gymnasium-facing names, imported on first use (PEP 562)."""
    if name not in _LAZY:
        raise AttributeError(f"module 'envs' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value  # later reads skip this function
    return value
