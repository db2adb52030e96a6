"""Regenerate a run's transitions from the actions its portable checkpoint recorded.

Every chunk is replayed in order through the run's env, from the seeded first reset,
and each transition is handed to the caller (the trainer refills its replay buffer with
them). After the last chunk the env stands exactly where the run stopped, in the middle
of an episode if it stopped there. Torch-free: offline tools use it too.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs import make_env
from training.run.checkpoint import CheckpointError, Manifest, TransitionDigest, load_chunk, load_manifest

# (obs, action, reward, next_obs, terminated) of one regenerated transition
OnTransition = Callable[[np.ndarray, np.ndarray, float, np.ndarray, bool], None]


@dataclass
class ReplayReport:
    """What a replay regenerated, and whether it matched the original run."""

    steps: int
    returns: list[float]  # of the episodes that ended, in order
    episode_return: float  # of the episode in progress at the end
    obs: np.ndarray  # the observation the run continues from
    differing_chunks: list[str]  # chunks whose regenerated transitions differ from the run's
    end_mismatches: int  # steps where the env ended an episode and the run did not, or the reverse
    seconds: float

    @property
    def reproduced(self) -> bool:
        """Bit for bit the transitions the run stored."""
        return not self.differing_chunks and not self.end_mismatches

    def summary(self) -> str:
        """One line for the log."""
        rate = self.steps / max(self.seconds, 1e-9)
        head = f"replayed {self.steps:,} recorded actions in {self.seconds:.1f} s ({rate:,.0f} steps/s)"
        if self.reproduced:
            return head + ": the transitions reproduce the original run bit for bit"
        return head + (
            f": {len(self.differing_chunks)} chunk(s) regenerate transitions that differ from the original run's "
            f"in the last bits ({self.end_mismatches} steps end an episode differently); another CPU, libm or "
            "MuJoCo build steps the env slightly differently. They are real transitions of the env under the "
            "recorded actions, and training continues on them"
        )


def replay(env, run_dir: Path, manifest: Manifest, on_transition: OnTransition | None = None) -> ReplayReport:
    """Step ``env`` through every recorded action of ``manifest``; see the module doc."""
    started = time.perf_counter()
    obs, _ = env.reset(seed=manifest.first_reset_seed)
    returns: list[float] = []
    episode_return, step, mismatches, differing = 0.0, 0, 0, []
    for chunk in manifest.chunks:
        if chunk.start != step:
            raise CheckpointError(f"{chunk.file} starts at step {chunk.start}, the chunks before it end at {step}")
        data = load_chunk(run_dir, chunk, manifest.act_dim)
        digest = TransitionDigest()
        for action, ended_by_run, truncated_by_run in zip(data.actions, data.terminated, data.truncated):
            next_obs, reward, terminated, truncated, _ = env.step(action)
            terminated, truncated = bool(terminated), bool(truncated)
            digest.update(obs, reward, next_obs, terminated)
            if on_transition is not None:
                on_transition(obs, action, reward, next_obs, terminated)
            episode_return += float(reward)
            mismatches += (terminated, truncated) != (bool(ended_by_run), bool(truncated_by_run))
            if ended_by_run or truncated_by_run:  # the run's episode ends keep the actions in step
                returns.append(episode_return)
                episode_return = 0.0
                obs, _ = env.reset()
            else:
                obs = next_obs
        step = chunk.end
        if digest.hexdigest() != chunk.transitions_sha256:
            differing.append(chunk.file)
    if step != manifest.step:
        raise CheckpointError(f"the chunks cover {step:,} steps, the checkpoint is at step {manifest.step:,}")
    return ReplayReport(step, returns, episode_return, obs, differing, mismatches, time.perf_counter() - started)


def buffer_observations(run_dir: Path, env_id: str, capacity: int) -> np.ndarray:
    """The observations a run's replay buffer holds (its newest ``capacity``), oldest
    first, regenerated from the run's checkpoint in a fresh env."""
    manifest = load_manifest(run_dir)
    store = np.zeros((min(capacity, max(manifest.step, 1)), manifest.obs_dim), np.float32)
    count = 0

    def keep(obs, _action, _reward, _next_obs, _terminated) -> None:
        nonlocal count
        store[count % len(store)] = obs
        count += 1

    env = make_env(env_id)
    try:
        replay(env, run_dir, manifest, keep)
    finally:
        env.close()
    if count <= len(store):
        return store[:count]
    return np.roll(store, -(count % len(store)), axis=0)
