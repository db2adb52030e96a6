"""Each equation of the method on its own."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import distributions as D

from model_format import SamplerSpec, transport_plan
from training.algo import losses
from training.algo.agent import TRFPAgent
from training.algo.flow import (
    gradient_cut,
    integrate,
    select_actions,
    squash,
    squash_log_det,
    standard_normal_log_prob,
    step_velocity,
    stochastic_tail,
)
from training.algo.networks import FlowActor, TwinCritic, mish
from training.run.config import TrainConfig

torch.manual_seed(0)


class KnownField(torch.nn.Module):
    """v(s, u, t) = 2t + 1 for every dimension, log-sigma fixed: u(1) = u(0) + 2.

    ``t`` is a [B, 1] tensor or one float for every row, as ``FlowActor`` takes it.
    """

    def __init__(self, log_sigma: float = -1.0):
        super().__init__()
        self.log_sigma = log_sigma

    def forward(self, obs, u, t):
        t = torch.full_like(u[:, :1], t) if isinstance(t, float) else t
        return (2.0 * t + 1.0).expand_as(u), torch.full_like(u, self.log_sigma)


def test_standard_normal_log_prob_matches_torch_distributions():
    x = torch.randn(5, 3)
    expected = D.Normal(0.0, 1.0).log_prob(x).sum(-1)
    torch.testing.assert_close(standard_normal_log_prob(x), expected)


def test_tail_transition_log_density_matches_gaussian():
    # Eq. surrogate_logp: log N(u_{k+1}; u_k + v dt, sigma^2 I) for one noisy step.
    field = KnownField(log_sigma=-0.7)
    plan = transport_plan(1, SamplerSpec(steps=1, tail=1, solver="euler", default_candidates=1), stochastic=True)
    u = torch.randn(4, 2)
    eps = torch.randn(1, 4, 2)
    u_next, log_prob, _ = stochastic_tail(field, None, u, plan, eps)
    mean = u + 1.0 * 1.0  # v(t=0) = 1, dt = 1
    expected = D.Normal(mean, math.exp(-0.7)).log_prob(u_next).sum(-1)
    torch.testing.assert_close(log_prob, expected)


def test_squash_log_det_matches_tanh_transform_and_rescale():
    u = torch.randn(6, 3) * 3
    scale, bias = torch.tensor([1.0, 0.4, 2.0]), torch.tensor([0.0, 0.1, -1.0])
    transform = D.ComposeTransform([D.TanhTransform(), D.AffineTransform(bias, scale)])
    torch.testing.assert_close(squash(u, scale, bias), transform(u))
    expected = transform.log_abs_det_jacobian(u, transform(u)).sum(-1)
    torch.testing.assert_close(squash_log_det(u, scale), expected, atol=1e-5, rtol=1e-5)


def test_squash_log_det_is_finite_far_in_the_tails():
    u = torch.tensor([[40.0, -40.0]])
    assert torch.isfinite(squash_log_det(u, torch.ones(2))).all()


def test_heun_step_is_exact_on_a_field_linear_in_time_and_euler_is_not():
    field, u0 = KnownField(), torch.zeros(3, 2)
    heun = SamplerSpec(steps=2, tail=0, solver="heun", default_candidates=1)
    euler = SamplerSpec(steps=2, tail=0, solver="euler", default_candidates=1)
    # Exact solution: u(1) = u(0) + integral_0^1 (2t + 1) dt = u(0) + 2.
    torch.testing.assert_close(integrate(field, None, u0, transport_plan(2, heun, False)), u0 + 2.0)
    u_euler = integrate(field, None, u0, transport_plan(2, euler, False))
    torch.testing.assert_close(u_euler, u0 + 1.5)  # 0.5 * (1 + 2): the left-point error


def test_heun_step_counts_two_evaluations():
    calls = []

    class Counting(KnownField):
        def forward(self, obs, u, t):
            calls.append(t if isinstance(t, float) else float(t[0]))
            return super().forward(obs, u, t)

    step = transport_plan(4, SamplerSpec(steps=4, tail=1, solver="heun", default_candidates=1), False)[0]
    step_velocity(Counting(), None, torch.zeros(1, 2), step)
    assert calls == [0.0, 0.25]


def test_transport_plan_prefix_heun_tail_euler_and_one_step_euler():
    spec = SamplerSpec(steps=4, tail=1, solver="heun", default_candidates=4)
    train = transport_plan(4, spec, stochastic=True)
    assert [s.second_order for s in train] == [True, True, True, False]
    assert [s.noisy for s in train] == [False, False, False, True]
    assert [s.noisy for s in transport_plan(4, spec, stochastic=False)] == [False] * 4
    one = transport_plan(1, spec, stochastic=False)
    assert len(one) == 1 and not one[0].second_order and (one[0].t0, one[0].t1) == (0.0, 1.0)
    assert gradient_cut(4, 1) == 3 and gradient_cut(4, 0) == 3 and gradient_cut(4, 2) == 2


def test_fewer_steps_compress_the_prefix_and_the_tail_keeps_its_trained_grid():
    # K=8, L=2 sampled in 4 stochastic steps: two Heun steps over the prefix [0, 0.75],
    # then the tail's two noisy Euler steps at 0.75 and 0.875 with dt = 1/8, as trained.
    spec = SamplerSpec(steps=8, tail=2, solver="heun", default_candidates=1)
    plan = transport_plan(4, spec, stochastic=True)
    assert [(s.t0, s.t1, s.second_order, s.noisy) for s in plan] == [
        (0.0, 0.375, True, False),
        (0.375, 0.75, True, False),
        (0.75, 0.875, False, True),
        (0.875, 1.0, False, True),
    ]
    field = lambda obs, u, t: (torch.ones_like(u), torch.zeros_like(u))  # noqa: E731 - v = 1, sigma = 1
    u, _, _ = stochastic_tail(field, None, torch.zeros(3, 2), plan, torch.zeros(4, 3, 2))
    torch.testing.assert_close(u, torch.ones(3, 2))  # v = 1 integrated over [0, 1]
    # Two steps leave no prefix step before the tail: refused, naming the counts it takes.
    with pytest.raises(ValueError, match=r"steps must be 1 \(one-step sampling\) or at least 3"):
        transport_plan(2, spec, stochastic=False)


@pytest.mark.parametrize("k,tail", [(4, 1), (3, 1), (7, 2), (5, 0), (6, 6)])
def test_the_plan_of_k_steps_is_the_training_grid_bit_for_bit(k, tail):
    # Training samples on t = i / K; the rule's prefix times i (K-L) / ((K-L) K) must be the
    # same floats, or a resumed run would no longer match the run it continues.
    spec = SamplerSpec(steps=k, tail=tail, solver="heun", default_candidates=1)
    for stochastic in (False, True):
        plan = transport_plan(k, spec, stochastic=stochastic)
        assert [(s.t0, s.t1) for s in plan] == [(i / k, (i + 1) / k) for i in range(k)]
        assert [s.prefix for s in plan] == [i < k - tail for i in range(k)]
        assert [s.noisy for s in plan] == [stochastic and i >= k - tail for i in range(k)]


def test_with_no_tail_every_step_is_a_prefix_step():
    spec = SamplerSpec(steps=4, tail=0, solver="heun", default_candidates=1)
    plan = transport_plan(2, spec, stochastic=True)
    assert [(s.t0, s.t1, s.second_order, s.noisy) for s in plan] == [(0.0, 0.5, True, False), (0.5, 1.0, True, False)]


def test_mish_matches_torch_and_its_gradient_is_right():
    x = torch.linspace(-30, 30, 2001, dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(mish(x), F.mish(x))
    assert torch.autograd.gradcheck(mish, (torch.randn(20, dtype=torch.float64, requires_grad=True),))
    # The no-grad path (one exp, in place) over the whole float32 range, input untouched.
    x = torch.cat([torch.linspace(-100, 100, 4001), torch.tensor([-1e4, 19.99, 20.01, 1e4, 3e38])])
    before = x.clone()
    with torch.no_grad():
        torch.testing.assert_close(mish(x), F.mish(x))
    assert torch.equal(x, before)


def test_flow_actor_takes_one_float_time_as_every_row_at_that_time():
    # The sampler passes its grid times as floats (their features cached); the field must
    # be the one of a [B, 1] tensor of that time, with gradients to the weights alike.
    actor = FlowActor(3, 2, (16, 16))
    obs, u = torch.randn(5, 3), torch.randn(5, 2)
    for t in (0.0, 0.25, 0.75, 1.0):
        v_float, s_float = actor(obs, u, t)
        v_tensor, s_tensor = actor(obs, u, torch.full((5, 1), t))
        torch.testing.assert_close(v_float, v_tensor, rtol=0, atol=1e-6)
        torch.testing.assert_close(s_float, s_tensor, rtol=0, atol=1e-6)
    v_float.sum().backward()
    assert all(p.grad is not None for p in actor.parameters())
    assert actor(obs[:2], u[:2], 0.25)[0].shape == (2, 2)  # the cached row fits any batch


def test_twin_critic_equals_two_separate_networks():
    critic = TwinCritic(3, 2, (8, 8))
    obs, act = torch.randn(5, 3), torch.randn(5, 2)
    q = critic(obs, act)
    for j in range(2):
        x = torch.cat([obs, act], -1)
        for i, (w, b) in enumerate(zip(critic.weights, critic.biases)):
            x = x @ w[j] + b[j, 0]
            if i < len(critic.weights) - 1:
                x = F.mish(x)
        torch.testing.assert_close(q[j], x.squeeze(-1), atol=1e-5, rtol=1e-5)


def test_soft_bellman_target():
    y = losses.soft_bellman_target(
        reward=torch.tensor([1.0, 2.0]),
        terminated=torch.tensor([0.0, 1.0]),
        next_q=torch.tensor([[5.0, 7.0], [4.0, 9.0]]),
        next_log_prob=torch.tensor([-2.0, 3.0]),
        alpha=torch.tensor(0.5),
        gamma=0.9,
    )
    # Row 0: 1 + 0.9 * (min(5, 4) - 0.5 * -2) = 5.5; row 1 is terminal: 2.
    torch.testing.assert_close(y, torch.tensor([5.5, 2.0]))


def test_critic_loss_is_the_sum_of_both_mean_squared_residuals():
    critic = TwinCritic(2, 1, (4,))
    obs, act, target = torch.randn(6, 2), torch.randn(6, 1), torch.randn(6)
    loss, _ = losses.critic_loss(critic, obs, act, target)
    q = critic(obs, act)
    torch.testing.assert_close(loss, F.mse_loss(q[0], target) + F.mse_loss(q[1], target))


def test_alpha_loss_raises_alpha_when_entropy_is_below_target():
    log_alpha = torch.zeros((), requires_grad=True)
    # Entropy -log_prob = -1 below the target 0 -> alpha must grow.
    losses.alpha_loss(log_alpha, torch.full((8,), 1.0), target_entropy=0.0)[0].backward()
    assert log_alpha.grad < 0  # gradient descent increases log_alpha
    log_alpha.grad = None
    losses.alpha_loss(log_alpha, torch.full((8,), -5.0), target_entropy=0.0)[0].backward()
    assert log_alpha.grad > 0


def test_straightening_loss_target_and_interpolation():
    u0, u_tg = torch.randn(5, 2), torch.randn(5, 2, requires_grad=True)
    t = torch.rand(5, 1)
    seen = {}

    class Constant(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.c = torch.nn.Parameter(torch.zeros(2))

        def forward(self, obs, x, t):
            seen["x"], seen["t"] = x, t
            return self.c.expand_as(x), torch.zeros_like(x)

    actor = Constant()
    loss, _ = losses.straightening_loss(actor, None, u0, u_tg, t)
    torch.testing.assert_close(seen["x"], t * u_tg.detach() + (1 - t) * u0)
    torch.testing.assert_close(loss, (u_tg.detach() - u0).pow(2).sum(-1).mean())
    loss.backward()
    assert u_tg.grad is None  # the target is a constant (stop-gradient)
    assert actor.c.grad is not None


def _agent(**overrides) -> TRFPAgent:
    config = TrainConfig(hidden_sizes=(16, 16), **overrides)
    return TRFPAgent(config, 3, torch.full((2,), -2.0).numpy(), torch.full((2,), 2.0).numpy(), torch.device("cpu"))


def test_rl_loss_gives_no_gradient_to_the_prefix():
    agent = _agent(straightening=False)
    obs, u0 = torch.randn(8, 3), torch.randn(8, 2)
    prefix_input = u0.clone().requires_grad_(True)
    u_cut = integrate(agent.actor, obs, prefix_input, agent.prefix_plan)  # built *with* a graph
    assert u_cut.requires_grad
    torch.manual_seed(1)
    agent.actor_loss(obs, u0, u_cut)[0].backward()
    assert prefix_input.grad is None  # nothing flowed back into the prefix computation
    truncated = [p.grad.clone() for p in agent.actor.parameters()]
    agent.actor.zero_grad()
    torch.manual_seed(1)
    agent.actor_loss(obs, u0, u_cut.detach())[0].backward()
    for grad, param in zip(truncated, agent.actor.parameters()):
        torch.testing.assert_close(grad, param.grad)


def test_rl_loss_gradient_only_comes_from_tail_evaluations():
    agent = _agent(straightening=False)
    times = []
    forward = agent.actor.forward

    def record(obs, u, t):
        if torch.is_grad_enabled():
            times.append(round(t if isinstance(t, float) else float(t[0]), 4))
        return forward(obs, u, t)

    agent.actor.forward = record
    obs, u0 = torch.randn(8, 3), torch.randn(8, 2)
    with torch.no_grad():
        u_cut = integrate(agent.actor, obs, u0, agent.prefix_plan)
    times.clear()
    agent.actor_loss(obs, u0, u_cut)
    assert times == [0.75]  # K=4, L=1: only the tail step at t_3 carries gradient


def test_straightening_target_is_the_noise_free_rollout():
    agent = _agent()
    obs, u0 = torch.randn(8, 3), torch.randn(8, 2)
    captured = {}
    original = losses.straightening_loss

    def spy(actor, obs_, u0_, u_target, t):
        captured["u_target"], captured["t"] = u_target, t
        return original(actor, obs_, u0_, u_target, t)

    losses.straightening_loss = spy
    try:
        with torch.no_grad():
            u_cut = integrate(agent.actor, obs, u0, agent.prefix_plan)
        agent.actor_loss(obs, u0, u_cut)
    finally:
        losses.straightening_loss = original
    with torch.no_grad():
        full = integrate(agent.actor, obs, u0, agent.prefix_plan + agent.tail_plan)  # eps = 0 everywhere
    torch.testing.assert_close(captured["u_target"], full)
    assert captured["t"].min() >= 0 and captured["t"].max() <= 0.75


@pytest.mark.parametrize("surrogate_u0", [True, False])
def test_surrogate_log_prob_is_prior_plus_tail_minus_squash(surrogate_u0):
    # Eq. surrogate_logp with the prior term (--surrogate-u0, the paper's), and the default
    # without it: the tail transition alone, minus the squashing's log-determinant.
    agent = _agent(surrogate_u0=surrogate_u0)
    obs, u0 = torch.randn(4, 3), torch.randn(4, 2)
    with torch.no_grad():
        u_cut = integrate(agent.actor, obs, u0, agent.prefix_plan)
        torch.manual_seed(3)
        action, log_prob, u_end, velocity = agent._sample(obs, u_cut, u0)
        _, log_sigma = agent.actor(obs, u_cut, torch.full((4, 1), 0.75))
        eps = (u_end - u_cut - 0.25 * velocity) / log_sigma.exp()
    expected = D.Normal(u_cut + 0.25 * velocity, log_sigma.exp()).log_prob(u_end).sum(-1) - squash_log_det(
        u_end, agent.action_scale
    )
    if surrogate_u0:
        expected = expected + D.Normal(0.0, 1.0).log_prob(u0).sum(-1)
    torch.testing.assert_close(log_prob, expected, atol=1e-4, rtol=1e-4)
    assert eps.abs().max() < 10
    assert (action.abs() <= 2.0).all()


def test_the_default_accounting_is_the_tail_term():
    # Decided by docs/results/entropy-decision.md; the sweeps pin their own accounting.
    assert TrainConfig().surrogate_u0 is False


def test_q_guided_selection_keeps_the_candidate_with_the_best_min_q():
    actor, critic = FlowActor(3, 2, (8,)), TwinCritic(3, 2, (8,))
    obs, noise = torch.randn(4, 3), torch.randn(4, 5, 2)
    plan = transport_plan(2, SamplerSpec(steps=4, tail=1, solver="heun", default_candidates=5), False)
    scale, bias = torch.ones(2), torch.zeros(2)
    chosen, best_q = select_actions(actor, critic, obs, noise, plan, scale, bias)
    with torch.no_grad():
        for b in range(4):
            cands = squash(integrate(actor, obs[b : b + 1].expand(5, 3), noise[b], plan), scale, bias)
            q = critic(obs[b : b + 1].expand(5, 3), cands).min(0).values
            torch.testing.assert_close(chosen[b], cands[q.argmax()], atol=1e-6, rtol=1e-5)
            torch.testing.assert_close(best_q[b], q.max(), atol=1e-6, rtol=1e-5)
