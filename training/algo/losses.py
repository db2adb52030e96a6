"""The TRFP losses, one small function each (paper Eqs. critic_loss, trunc_obj, lfm, alpha_loss).

Each returns ``(loss, metrics)``: the metrics are detached scalars under namespaced names
(``losses/...``, ``train/...``) that the trainer logs as they are.
"""

from __future__ import annotations

import torch

from training.algo.networks import FlowActor, TwinCritic


def soft_bellman_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor,
    alpha: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """y = r + gamma (1 - done) (min_j Q_target_j(s', a') - alpha log pi~(a'|s')).

    ``next_q`` is [2, B] from the target critics; ``next_log_prob`` is the surrogate
    log-likelihood (Eq. surrogate_logp) of the sampled a'. Truncated episodes are not
    terminal, so only ``terminated`` stops the bootstrap.
    """
    soft_value = next_q.min(dim=0).values - alpha * next_log_prob
    return reward + gamma * (1.0 - terminated) * soft_value


def critic_loss(
    critic: TwinCritic, obs: torch.Tensor, action: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Sum over the twin critics of the mean squared soft Bellman residual (Eq. critic_loss)."""
    q = critic(obs, action)
    loss = (q - target.detach()).pow(2).mean(dim=1).sum()
    return loss, {"losses/critic": loss.detach(), "train/q_mean": q.detach().mean()}


def truncated_actor_loss(
    alpha: torch.Tensor, log_prob: torch.Tensor, q: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_trunc = E[alpha log pi~ - Q(s, a)] (Eq. trunc_obj).

    ``q`` is [2, B] from critics used as constants; the minimum of the twins is taken.
    The caller supplies ``log_prob`` and actions computed from a detached prefix state,
    so gradients reach only the tail (Sec. 4.3).
    """
    loss = (alpha.detach() * log_prob - q.min(dim=0).values).mean()
    return loss, {"losses/actor": loss.detach()}


def straightening_loss(
    actor: FlowActor,
    obs: torch.Tensor,
    u0: torch.Tensor,
    u_target: torch.Tensor,
    t: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_fm = E || v(s, x_t, t) - (u_tg - u0) ||^2, x_t = t u_tg + (1 - t) u0 (Eq. lfm).

    ``u_target`` is the noise-free rollout from the same ``u0`` and is a constant here;
    ``t`` [B, 1] is drawn from U[0, (K-L)/K] by the caller. The squared norm is summed
    over action dims and averaged over the batch, as the equation is written.
    """
    u_target = u_target.detach()
    x_t = t * u_target + (1.0 - t) * u0
    velocity, _ = actor(obs, x_t, t)
    loss = (velocity - (u_target - u0)).pow(2).sum(-1).mean()
    return loss, {"losses/fm": loss.detach()}


def alpha_loss(
    log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_alpha = E[-alpha (log pi~ + H_target)] (Eq. alpha_loss), alpha = exp(log_alpha).

    When the entropy -log pi~ is below the target, the bracket is positive and a
    gradient step raises alpha.
    """
    loss = -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()
    return loss, {"losses/alpha": loss.detach()}
