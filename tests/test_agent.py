"""The agent: one update moves every network, the tail-off ablation trains."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.algo.agent import TRFPAgent
from training.algo.flow import (
    integrate,
)
from training.run.config import TrainConfig

torch.manual_seed(0)


def _agent(**overrides) -> TRFPAgent:
    config = TrainConfig(**{"hidden_sizes": (16, 16)} | overrides)
    return TRFPAgent(config, 3, torch.full((2,), -2.0).numpy(), torch.full((2,), 2.0).numpy(), torch.device("cpu"))


@pytest.mark.parametrize("tail", [0, 1, 2])
def test_update_runs_and_changes_every_network(tail):
    agent = _agent(tail_steps=tail, batch_size=16, surrogate_u0=tail == 0)  # L = 0 needs --surrogate-u0
    from training.algo.buffer import ReplayBuffer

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
    agent = _agent(tail_steps=0, straightening=False, surrogate_u0=True)
    obs, u0 = torch.randn(8, 3), torch.randn(8, 2)
    with torch.no_grad():
        u_cut = integrate(agent.actor, obs, u0, agent.prefix_plan)
    agent.actor_loss(obs, u0, u_cut)[0].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())


def _fixed_batch(n: int = 64):
    from training.algo.buffer import Batch

    g = torch.Generator().manual_seed(3)
    return Batch(
        torch.randn(n, 3, generator=g),
        torch.rand(n, 2, generator=g) * 4 - 2,
        torch.randn(n, generator=g),
        torch.randn(n, 3, generator=g),
        (torch.rand(n, generator=g) < 0.1).float(),
    )


@pytest.mark.parametrize("prefix_network", ["shared", "separate"])
def test_a_bf16_update_moves_the_losses_as_fp32_does(prefix_network):
    # Same seed, same batch, 20 updates: bf16 compute (fp32 masters) tracks fp32 within 2%
    # of each loss's scale, and the masters and Adam state stay fp32.
    batch, runs = _fixed_batch(), {}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        agent = _agent(precision=precision, prefix_network=prefix_network, hidden_sizes=(64, 64))
        history = []
        for _ in range(20):
            metrics = agent.update(batch)
            history.append([float(metrics[k]) for k in ("losses/critic", "losses/actor", "losses/fm")])
        runs[precision] = (agent, torch.tensor(history))
    (_, fp32), (agent16, bf16) = runs["fp32"], runs["bf16"]
    scale = fp32.abs().amax(dim=0)
    assert ((bf16 - fp32).abs().amax(dim=0) <= 0.02 * scale).all(), (fp32[-1], bf16[-1])
    assert not torch.allclose(fp32[0], fp32[-1])  # the losses did move
    assert all(p.dtype == torch.float32 for p in agent16.actor.parameters())
    state = agent16.critic_opt.state_dict()["state"]
    assert all(s["exp_avg"].dtype == torch.float32 for s in state.values())
    # The bf16 working copies hold the masters as they are after the last step.
    for copy in (agent16.compute.critic, agent16.compute.critic_target, agent16.compute.fields.sde):
        for master, working in zip(copy.masters, copy.working):
            assert working.dtype == torch.bfloat16 and torch.equal(working, master.detach().to(torch.bfloat16))
    assert agent16.compute.fields.separate == (prefix_network == "separate")


def test_bf16_twins_take_fp32_give_fp32_and_stay_close_to_the_masters():
    from training.algo.networks import FlowActor, TwinCritic
    from training.algo.precision import Bf16Copy

    actor, critic = FlowActor(3, 2, (16, 16)), TwinCritic(3, 2, (16, 16))
    obs, u, t = torch.randn(5, 3), torch.randn(5, 2), torch.rand(5, 1)
    velocity, log_sigma = Bf16Copy(actor)(obs, u, t)
    q = Bf16Copy(critic)(obs, u)
    assert velocity.dtype == log_sigma.dtype == q.dtype == torch.float32
    ref_velocity, _ = actor(obs, u, t)
    assert torch.allclose(velocity, ref_velocity, atol=0.05) and not torch.equal(velocity, ref_velocity)
    assert torch.allclose(q, critic(obs, u), atol=0.05)


def test_bf16_gradients_reach_the_masters_as_fp32_overwritten_not_accumulated():
    from training.algo.networks import FlowActor
    from training.algo.precision import Bf16Copy

    actor = FlowActor(3, 2, (16, 16))
    twin = Bf16Copy(actor)
    obs, u = torch.randn(5, 3), torch.randn(5, 2)
    grads = []
    for _ in range(2):
        velocity, log_sigma = twin(obs, u, 0.5)
        velocity.sum().backward()
        expected = [w.grad.float() for w in twin.working]
        twin.grads_to_masters()
        assert all(w.grad is None for w in twin.working)
        for master, grad in zip(twin.masters, expected):
            assert master.grad.dtype == torch.float32 and torch.equal(master.grad, grad)
        grads.append([m.grad.clone() for m in twin.masters])
    assert all(torch.equal(a, b) for a, b in zip(*grads))  # the same loss twice: not summed
    # A parameter that got no gradient this time leaves its master's at None (Adam skips it).
    velocity, _ = twin(obs, u, 0.5)
    velocity.sum().backward()
    twin.working[0].grad = None
    twin.grads_to_masters()
    assert twin.masters[0].grad is None and twin.masters[1].grad is not None


def test_precision_auto_follows_the_hardware(monkeypatch):
    from training.algo import precision

    monkeypatch.setattr(precision, "cpu_bf16_matmul", lambda: True)
    assert precision.resolve_precision("auto", torch.device("cpu")) == "bf16"
    assert precision.resolve_precision("auto", torch.device("cpu"), resumed="fp32") == "fp32"  # a run keeps its own
    assert precision.resolve_precision("fp32", torch.device("cpu"), resumed="bf16") == "fp32"  # unless asked
    assert precision.resolve_precision("auto", torch.device("cuda")) == "fp32"  # not measured on CUDA
    monkeypatch.setattr(precision, "cpu_bf16_matmul", lambda: False)
    assert precision.resolve_precision("auto", torch.device("cpu")) == "fp32"
    assert precision.resolve_precision("auto", torch.device("cpu"), resumed="bf16") == "bf16"
    assert precision.resolve_precision("bf16", torch.device("cpu")) == "bf16"
    from training.run.config import TrainConfig

    assert TrainConfig().precision == "auto"  # the default (bf16 where the CPU multiplies it in hardware)


def test_acting_at_batch_one_runs_on_one_thread_and_restores_the_count(monkeypatch):
    from training.algo import agent as agent_module
    from training.algo.numerics import one_thread

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with one_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        seen = []
        real_integrate = agent_module.integrate
        monkeypatch.setattr(
            agent_module, "integrate", lambda *a: seen.append(torch.get_num_threads()) or real_integrate(*a)
        )
        agent = _agent()
        agent.explore(torch.randn(3).numpy())
        assert seen == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_adam_is_fused_and_stays_fused_after_loading_an_older_checkpoint():
    agent = _agent(prefix_network="separate")
    optimizers = (agent.actor_opt, agent.critic_opt, agent.alpha_opt, agent.ode_opt)
    assert all(group["fused"] for opt in optimizers for group in opt.param_groups)
    agent.update(_fixed_batch())
    state = agent.state_dict()
    for name in ("actor_opt", "critic_opt", "alpha_opt", "ode_opt"):  # as saved before fused Adam
        for group in state[name]["param_groups"]:
            group["fused"] = None
    again = _agent(prefix_network="separate")
    again.load_state_dict(state)
    reloaded = (again.actor_opt, again.critic_opt, again.alpha_opt, again.ode_opt)
    assert all(group["fused"] for opt in reloaded for group in opt.param_groups)
    again.update(_fixed_batch())  # the loaded Adam state steps under the fused kernel


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_explore_keeps_a_saturated_action_inside_an_asymmetric_box(sign):
    # tanh(+-30) is +-1 in float32, and tanh * scale + bias leaves this box by one ulp
    # (dim 0 above high at +30, dim 1 below low at -30): explore clips, as the export does.
    low, high = np.array([-1.1, 0.3], np.float32), np.array([0.2, 1.7], np.float32)
    agent = TRFPAgent(TrainConfig(hidden_sizes=(16, 16)), 3, low, high, torch.device("cpu"))
    sample = agent._sample
    agent._sample = lambda obs, u_cut, u0, fields=None: sample(obs, torch.full_like(u_cut, 30.0 * sign), u0, fields)
    action = agent.explore(np.zeros(3, np.float32))
    assert np.all(action >= low) and np.all(action <= high), action
    assert np.array_equal(action, high if sign > 0 else low)  # saturated: the box's edge itself


def test_explore_on_a_symmetric_box_is_exact_without_the_clip():
    # MuJoCo's boxes are symmetric: bias is 0 and scale is high, so tanh * scale + bias never
    # leaves the box and the clip changes no action (the runs in progress stay bit for bit).
    high = np.array([1.0, 0.4], np.float32)
    agent = TRFPAgent(TrainConfig(hidden_sizes=(16, 16)), 3, -high, high, torch.device("cpu"))
    sample = agent._sample
    raw = []

    def spy(obs, u_cut, u0, fields=None):
        out = sample(obs, u_cut * 40.0, u0, fields)  # far into tanh's saturation, and around it
        raw.append(out[0].clone())
        return out

    agent._sample = spy
    for _ in range(50):
        action = agent.explore(np.random.randn(3).astype(np.float32))
        assert np.array_equal(action, raw[-1][0].numpy())
    assert np.array_equal(np.abs(np.concatenate([r.numpy() for r in raw])).max(0), high)  # the edges were hit
