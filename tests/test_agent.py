"""The agent: one update moves every network, the tail-off ablation trains."""

from __future__ import annotations

import pytest
import torch

from training.agent import TRFPAgent
from training.config import TrainConfig
from training.flow import (
    integrate,
)

torch.manual_seed(0)


def _agent(**overrides) -> TRFPAgent:
    config = TrainConfig(hidden_sizes=(16, 16), **overrides)
    return TRFPAgent(config, 3, torch.full((2,), -2.0).numpy(), torch.full((2,), 2.0).numpy(), torch.device("cpu"))


@pytest.mark.parametrize("tail", [0, 1, 2])
def test_update_runs_and_changes_every_network(tail):
    agent = _agent(tail_steps=tail, batch_size=16)
    from training.buffer import ReplayBuffer

    buffer = ReplayBuffer(64, 3, 2, torch.device("cpu"))
    for _ in range(64):
        buffer.add(torch.randn(3).numpy(), torch.rand(2).numpy(), 1.0, torch.randn(3).numpy(), False)
    before = [p.clone() for p in agent.actor.parameters()] + [p.clone() for p in agent.critic.parameters()]
    alpha_before = float(agent.alpha.detach())
    metrics = agent.update(buffer.sample(16))
    after = list(agent.actor.parameters()) + list(agent.critic.parameters())
    assert all(not torch.equal(a, b) for a, b in zip(before, after))
    assert float(agent.alpha.detach()) != alpha_before
    assert all(torch.isfinite(v) for v in metrics.values())


def test_tail_off_ablation_still_trains_the_actor():
    agent = _agent(tail_steps=0, straightening=False)
    obs, u0 = torch.randn(8, 3), torch.randn(8, 2)
    with torch.no_grad():
        u_cut = integrate(agent.actor, obs, u0, agent.prefix_plan)
    agent.actor_loss(obs, u0, u_cut)[0].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())
