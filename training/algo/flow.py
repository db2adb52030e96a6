"""The hybrid ODE-prefix / SDE-tail sampler in PyTorch (paper Sec. 4.1, 4.2, 4.5).

All flow states ``u`` live in the pre-squash space; only the final state is squashed
into the env's action box: ``a = tanh(u_K) * scale + bias``.
"""

from __future__ import annotations

import math

import torch

from model_format import Step
from training.algo.networks import FlowActor, TwinCritic, VelocityFields

# ``actor`` arguments below take one FlowActor (both fields) or a VelocityFields.
Fields = FlowActor | VelocityFields

LOG_2PI = math.log(2.0 * math.pi)
LOG_2 = math.log(2.0)


def standard_normal_log_prob(x: torch.Tensor) -> torch.Tensor:
    """log N(x; 0, I), summed over the last dimension."""
    return -0.5 * (x.pow(2).sum(-1) + x.shape[-1] * LOG_2PI)


def squash(u: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Map a pre-squash state into the action box: tanh, then rescale."""
    return torch.tanh(u) * scale + bias


def squash_log_det(u: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """log |det d squash(u) / du|, summed over dims, computed stably.

    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)); the rescale adds sum(log scale).
    """
    return (2.0 * (LOG_2 - u - torch.nn.functional.softplus(-2.0 * u))).sum(-1) + torch.log(scale).sum()


def step_velocity(
    actor: Fields, obs: torch.Tensor, u: torch.Tensor, step: Step
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Velocity used to advance ``u`` over ``step`` and the log-sigma at its start.

    Euler: v(s, u, t0). Heun (explicit trapezoid): the mean of v at t0 and of v at t1
    after an Euler predictor; it costs two evaluations. Both evaluations use the step's
    field (v_ode on a prefix step, so Heun's corrector at (K-L)/K too).
    """
    actor = VelocityFields.of(actor).at(step)
    dt = step.t1 - step.t0
    v0, log_sigma = actor(obs, u, float(step.t0))
    if not step.second_order:
        return v0, log_sigma
    v1, _ = actor(obs, torch.add(u, v0, alpha=dt), float(step.t1))
    return torch.add(v0, v1).mul_(0.5), log_sigma


def integrate(actor: Fields, obs: torch.Tensor, u: torch.Tensor, steps: list[Step]) -> torch.Tensor:
    """Noise-free integration of ``u`` over ``steps`` (noisy steps run with eps = 0)."""
    for step in steps:
        velocity, _ = step_velocity(actor, obs, u, step)
        u = torch.add(u, velocity, alpha=step.t1 - step.t0)
    return u


def stochastic_tail(
    actor: Fields, obs: torch.Tensor, u: torch.Tensor, steps: list[Step], eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run ``steps`` from ``u``; a noisy step is ``u + v dt + sigma * eps_k`` (Eq. 3).

    ``eps`` is [len(steps), B, A]. Returns the end state, the tail transitions'
    log-density sum_k log N(u_{k+1}; u_k + v dt, sigma^2 I) (each term equals
    log N(eps_k) - sum log sigma_k), and the velocity of the first step (the noise-free
    rollout from the same start shares it, which the straightening target reuses).
    """
    log_prob = torch.zeros(u.shape[0], dtype=u.dtype, device=u.device)
    first_velocity = None
    for k, step in enumerate(steps):
        velocity, log_sigma = step_velocity(actor, obs, u, step)
        if first_velocity is None:
            first_velocity = velocity
        u = u + (step.t1 - step.t0) * velocity
        if step.noisy:
            if step.second_order:
                raise ValueError("a noisy tail step must be an Euler step")
            u = u + log_sigma.exp() * eps[k]
            log_prob = log_prob + standard_normal_log_prob(eps[k]) - log_sigma.sum(-1)
    assert first_velocity is not None, "the tail has at least one step"
    return u, log_prob, first_velocity


def gradient_cut(n_steps: int, tail: int) -> int:
    """Index of the first step the RL loss differentiates through (Sec. 4.3).

    The prefix output u_{K-L} is detached. With the tail turned off (L = 0) the RL
    gradient still needs a path, so it flows through the last (deterministic) step.
    """
    return n_steps - max(tail, 1)


@torch.no_grad()
def score_candidates(
    actor: Fields,
    critic: TwinCritic,
    obs: torch.Tensor,
    noise: torch.Tensor,
    steps: list[Step],
    scale: torch.Tensor,
    bias: torch.Tensor,
    tail_noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """All N candidates per observation and their scores min(q1, q2).

    ``obs`` [B, D], ``noise`` [B, N, A] (the candidates' u0). Noisy steps in ``steps``
    take ``tail_noise`` [n_noisy, B, N, A]. Returns actions [B, N, A] and scores [B, N].
    """
    batch, n_cand, act_dim = noise.shape
    obs_rep = obs.repeat_interleave(n_cand, dim=0)
    u = noise.reshape(batch * n_cand, act_dim)
    noisy = iter(tail_noise.reshape(-1, batch * n_cand, act_dim) if tail_noise is not None else ())
    for step in steps:
        velocity, log_sigma = step_velocity(actor, obs_rep, u, step)
        u = u + (step.t1 - step.t0) * velocity
        if step.noisy:
            u = u + log_sigma.exp() * next(noisy)
    actions = torch.clamp(squash(u, scale, bias), bias - scale, bias + scale)  # rounding stays in the box
    q = critic(obs_rep, actions).min(dim=0).values.view(batch, n_cand)
    return actions.view(batch, n_cand, act_dim), q


def select_actions(
    actor: Fields,
    critic: TwinCritic,
    obs: torch.Tensor,
    noise: torch.Tensor,
    steps: list[Step],
    scale: torch.Tensor,
    bias: torch.Tensor,
    tail_noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Q-guided selection (Sec. 4.5): of N candidates per observation, keep the best.

    Arguments as ``score_candidates``; returns actions [B, A] and their scores [B].
    """
    actions, q = score_candidates(actor, critic, obs, noise, steps, scale, bias, tail_noise)
    best_q, best = q.max(dim=1)
    return actions[torch.arange(actions.shape[0]), best], best_q
