"""What the decoupled-prefix question needs to see over training, logged with each evaluation
(as ``diag/<name>``):

- ``residual_t0``, ``residual_prefix_end``: the straightening residual
  ``|| v_ode(s, x_t, t) - (u_tg - u0) ||^2`` (Eq. lfm, summed over action dims, batch mean)
  at t = 0, where one-step sampling queries the field, and at t = (K-L)/K;
- ``one_step_gap``: mean L2 distance (action space) between the one-step action and the
  standard K-step action from the same u0 (tail dropped, no selection);
- ``rl_fm_grad_ratio``, ``rl_fm_grad_cosine``: with a shared network, the norm ratio and
  cosine of the gradients of L_trunc and of lambda_fm L_fm on the actor's parameters
  (how much the RL loss reshapes the prefix field); empty with a separate prefix;
- ``surrogate_log_prob``, ``mc_log_prob``: the surrogate log-likelihood the losses use
  (Eq. surrogate_logp) beside a Monte Carlo estimate of the true log-density of the
  sampled actions, ``log p(a|s) = log E_{u0}[N(u_K; mu(u0), sigma(u0)^2)] - log|det|``:
  the last tail transition is Gaussian given everything before it, so a mixture over M
  draws of the rest is an estimate of the action density (its negative mean is the
  action entropy).
"""

from __future__ import annotations

import math

import torch

from model_format import transport_plan
from training.algo.buffer import Batch
from training.algo.flow import integrate, squash, squash_log_det, standard_normal_log_prob, step_velocity

MC_STATES = 8  # states of the Monte Carlo entropy estimate
MC_COMPONENTS = 256  # mixture components per state
MC_SAMPLES = 64  # sampled actions per state


def field_residual(field, obs: torch.Tensor, u0: torch.Tensor, u_target: torch.Tensor, t: float) -> float:
    """Eq. lfm's residual of one velocity field at one time ``t`` for every row, averaged."""
    t_col = torch.full((obs.shape[0], 1), t, device=obs.device)
    x_t = t_col * u_target + (1.0 - t_col) * u0
    velocity, _ = field(obs, x_t, t_col)
    return float((velocity - (u_target - u0)).pow(2).sum(-1).mean())


def straightening_residual(agent, obs: torch.Tensor, u0: torch.Tensor, u_target: torch.Tensor, t: float) -> float:
    """Eq. lfm's residual of the agent's v_ode at one time ``t``, averaged over rows."""
    return field_residual(agent.fields.ode, obs, u0, u_target, t)


def gradient_alignment(agent, batch: Batch) -> tuple[float, float]:
    """Norm ratio and cosine of the L_trunc and lambda_fm L_fm gradients on the shared actor."""
    with torch.no_grad():
        u0 = torch.randn(batch.obs.shape[0], agent.act_dim, device=agent.device)
        u_cut = integrate(agent.fields, batch.obs, u0, agent.prefix_plan)
    (rl_loss, _), (fm_loss, _), _ = agent.actor_loss_terms(batch.obs, u0, u_cut)
    params = [p for p in agent.actor.parameters() if p.requires_grad]
    rl = torch.autograd.grad(rl_loss, params, retain_graph=True, allow_unused=True)
    fm = torch.autograd.grad(agent.config.fm_weight * fm_loss, params, allow_unused=True)
    flat = lambda grads: torch.cat(  # noqa: E731
        [(g if g is not None else torch.zeros_like(p)).flatten() for g, p in zip(grads, params)]
    )
    rl_flat, fm_flat = flat(rl), flat(fm)
    ratio = float(rl_flat.norm() / fm_flat.norm().clamp_min(1e-12))
    cosine = float(torch.nn.functional.cosine_similarity(rl_flat, fm_flat, dim=0))
    return ratio, cosine


@torch.no_grad()
def action_log_density_samples(agent, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Per-action surrogate log-likelihood and Monte Carlo log-density, [S * MC_SAMPLES] each.

    ``obs`` is [S, D]; for each state, M mixture components (u0 and earlier tail noise)
    give the Gaussian of the last tail transition, and MC_SAMPLES fresh actions are
    scored against the mixture. None when the last tail transition is noise-free.
    """
    n_states, act_dim = obs.shape[0], agent.act_dim
    last = agent.tail_plan[-1]
    if not last.noisy:
        return None

    def last_transition(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-sigma of the last tail transition, for n draws of the rest per state."""
        obs_rep = obs.repeat_interleave(n, dim=0)
        u = integrate(agent.fields, obs_rep, torch.randn(n_states * n, act_dim, device=obs.device), agent.prefix_plan)
        for step in agent.tail_plan[:-1]:
            velocity, log_sigma = step_velocity(agent.fields, obs_rep, u, step)
            u = u + (step.t1 - step.t0) * velocity
            if step.noisy:
                u = u + log_sigma.exp() * torch.randn_like(u)
        velocity, log_sigma = step_velocity(agent.fields, obs_rep, u, last)
        return u + (last.t1 - last.t0) * velocity, log_sigma

    # Mixture components, and independently drawn actions scored against them.
    mu, log_sigma = (x.view(n_states, 1, MC_COMPONENTS, act_dim) for x in last_transition(MC_COMPONENTS))
    mu_s, log_sigma_s = last_transition(MC_SAMPLES)
    u_end = mu_s + log_sigma_s.exp() * torch.randn_like(mu_s)
    z = (u_end.view(n_states, MC_SAMPLES, 1, act_dim) - mu) / log_sigma.exp()
    component_log_prob = standard_normal_log_prob(z) - log_sigma.sum(-1)  # [S, MC_SAMPLES, M]
    mixture = torch.logsumexp(component_log_prob, dim=-1) - math.log(MC_COMPONENTS)
    mc = mixture.flatten() - squash_log_det(u_end, agent.action_scale)

    # The surrogate the losses use, on actions of the same states.
    obs_rep = obs.repeat_interleave(MC_SAMPLES, dim=0)
    u0 = torch.randn(obs_rep.shape[0], act_dim, device=obs.device)
    _, surrogate, _, _ = agent._sample(obs_rep, integrate(agent.fields, obs_rep, u0, agent.prefix_plan), u0)
    return surrogate.flatten(), mc


def action_log_densities(agent, obs: torch.Tensor) -> tuple[float, float]:
    """Means of ``action_log_density_samples`` (NaN, NaN without a noisy last transition)."""
    samples = action_log_density_samples(agent, obs)
    if samples is None:
        return float("nan"), float("nan")
    return float(samples[0].mean()), float(samples[1].mean())


def diagnostics(agent, batch: Batch) -> dict[str, float]:
    """All diagnostics of the module docstring on a replay batch (a few states for the entropy)."""
    obs = batch.obs
    with torch.no_grad():
        u0 = torch.randn(obs.shape[0], agent.act_dim, device=agent.device)
        # u_tg: the noise-free rollout of the whole sampler, the standard action's u_K.
        u_target = integrate(agent.fields, obs, u0, transport_plan(agent.sampler.steps, agent.sampler, False))
        standard = squash(u_target, agent.action_scale, agent.action_bias)
        u_one = integrate(agent.fields, obs, u0, transport_plan(1, agent.sampler, False))
        one_step = squash(u_one, agent.action_scale, agent.action_bias)
        out = {
            "diag/residual_t0": straightening_residual(agent, obs, u0, u_target, 0.0),
            "diag/residual_prefix_end": straightening_residual(agent, obs, u0, u_target, agent.prefix_end),
            "diag/one_step_gap": float((one_step - standard).norm(dim=-1).mean()),
        }
    if not agent.fields.separate and agent.config.straightening and agent.config.fm_weight > 0:
        out["diag/rl_fm_grad_ratio"], out["diag/rl_fm_grad_cosine"] = gradient_alignment(agent, batch)
    out["diag/surrogate_log_prob"], out["diag/mc_log_prob"] = action_log_densities(agent, obs[:MC_STATES])
    return out
