"""Replay buffer held as preallocated tensors on the training device."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A minibatch of transitions; ``reward`` and ``terminated`` are [B]."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class ReplayBuffer:
    """A ring buffer of (s, a, r, s', terminated) with uniform sampling."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device):
        self.capacity, self.device = capacity, device
        self.obs = torch.zeros(capacity, obs_dim, device=device)
        self.next_obs = torch.zeros(capacity, obs_dim, device=device)
        self.action = torch.zeros(capacity, act_dim, device=device)
        self.reward = torch.zeros(capacity, device=device)
        self.terminated = torch.zeros(capacity, device=device)
        self.position = 0
        self.size = 0

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool) -> None:
        """Store one transition, overwriting the oldest when full."""
        i = self.position
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.action[i] = torch.as_tensor(action, dtype=torch.float32)
        self.reward[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.terminated[i] = float(terminated)
        self.position = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        """A uniform minibatch (with replacement), drawn with torch's seeded RNG."""
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        return Batch(self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx])

    def state_dict(self) -> dict:
        """The stored transitions, oldest first, for checkpoints."""
        n = self.size
        order = (torch.arange(n, device=self.device) + (self.position if n == self.capacity else 0)) % self.capacity
        return {name: getattr(self, name)[order].cpu() for name in FIELDS} | {"size": n}

    def load_state_dict(self, state: dict) -> None:
        """Inverse of ``state_dict``; the capacity may differ (the newest are kept)."""
        n = min(state["size"], self.capacity)
        for name in FIELDS:
            getattr(self, name)[:n] = state[name][state["size"] - n :].to(self.device)
        self.size, self.position = n, n % self.capacity
