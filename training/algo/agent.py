"""The TRFP agent: networks, optimizers and one update in the order of Algorithm 1."""

from __future__ import annotations

import contextlib
import copy
from typing import NamedTuple

import numpy as np
import torch

from model_format import SamplerSpec, transport_plan
from training.algo import losses
from training.algo.buffer import Batch
from training.algo.flow import (
    gradient_cut,
    integrate,
    select_actions,
    squash,
    squash_log_det,
    standard_normal_log_prob,
    stochastic_tail,
)
from training.algo.networks import FlowActor, TwinCritic, VelocityFields
from training.algo.numerics import one_thread
from training.algo.optim import adam, adam_step, load_optimizer
from training.algo.precision import Bf16Copy
from training.run.config import TrainConfig

# Acting calls of at most this many rows (observations x candidates) run on one thread:
# below it, splitting each small matmul over threads costs more than it saves.
SMALL_ROWS = 64


class UpdateNetworks(NamedTuple):
    """One set of the agent's networks: the fp32 masters (``TRFPAgent.modules``), or the
    bf16 working copies of them that an update runs on (``TRFPAgent.compute``)."""

    fields: VelocityFields
    critic: TwinCritic | Bf16Copy
    critic_target: TwinCritic | Bf16Copy


def build_actors(config: TrainConfig, obs_dim: int, act_dim: int) -> tuple[FlowActor, FlowActor | None]:
    """The actor networks of a config: v_sde (with sigma head) and, for a separate prefix, v_ode.

    ``shared``: one network serves as both fields, the second item is None.
    """
    actor = FlowActor(obs_dim, act_dim, tuple(config.hidden_sizes))
    if config.prefix_network == "shared":
        return actor, None
    return actor, FlowActor(obs_dim, act_dim, tuple(config.hidden_sizes), sigma_head=False)


def build_critic(config: TrainConfig, obs_dim: int, act_dim: int) -> TwinCritic:
    """The twin critics of a config."""
    return TwinCritic(obs_dim, act_dim, config.critic_sizes)


def build_sampler(config: TrainConfig) -> SamplerSpec:
    """The card's sampler section of a config (training K, L, solver, N, prefix network)."""
    return SamplerSpec(
        steps=config.flow_steps,
        tail=config.tail_steps,
        solver=config.solver,
        default_candidates=config.eval_candidates,
        prefix_network=config.prefix_network,
    )


class TRFPAgent:
    """Flow actor(s), twin critics with targets, and the temperature alpha.

    The narrow interface the trainer uses: ``explore`` (the full stochastic hybrid
    sampler), ``act`` (deterministic transport with Q-guided selection), ``update``.
    ``actor`` is v_sde (and v_ode too with a shared prefix); ``ode_actor`` is the separate
    prefix network v_ode, or None.
    """

    def __init__(
        self,
        config: TrainConfig,
        obs_dim: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        device: torch.device,
    ):
        self.config, self.device = config, device
        self.obs_dim, self.act_dim = obs_dim, len(action_low)
        low = torch.as_tensor(action_low, dtype=torch.float32, device=device)
        high = torch.as_tensor(action_high, dtype=torch.float32, device=device)
        self.action_scale, self.action_bias = (high - low) / 2.0, (high + low) / 2.0
        self.action_low, self.action_high = low, high  # the env's box, which explore clamps to

        actor, ode_actor = build_actors(config, obs_dim, self.act_dim)
        self.actor = actor.to(device)
        self.ode_actor = None if ode_actor is None else ode_actor.to(device)
        self.fields = VelocityFields(self.ode_actor or self.actor, self.actor)
        self.critic = build_critic(config, obs_dim, self.act_dim).to(device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(np.log(config.init_alpha), dtype=torch.float32, device=device)
        self.log_alpha.requires_grad_(True)
        self.target_entropy = -float(self.act_dim) if config.target_entropy is None else config.target_entropy

        self._online_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.actor_opt = adam(self.actor.parameters(), config.actor_lr)
        # A separate v_ode has its own Adam state, so L_fm is scaled on its own.
        self.ode_opt = None
        if self.ode_actor is not None:
            self.ode_opt = adam(self.ode_actor.parameters(), config.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), config.critic_lr)
        self.alpha_opt = adam([self.log_alpha], config.alpha_lr)

        # What the update's forward and backward passes run on: the fp32 modules, or bf16
        # working copies of them (training.algo.precision); acting, evaluation, diagnostics and
        # export use the fp32 modules (``self.modules``). The trainer resolves ``auto``
        # before it builds the agent; an agent built directly with ``auto`` computes in fp32.
        self.modules = UpdateNetworks(self.fields, self.critic, self.critic_target)
        self.compute = self.modules
        if config.precision == "bf16":
            ode = Bf16Copy(self.fields.ode)
            sde = ode if not self.fields.separate else Bf16Copy(self.fields.sde)
            self.compute = UpdateNetworks(VelocityFields(ode, sde), Bf16Copy(self.critic), Bf16Copy(self.critic_target))

        self.sampler = build_sampler(config)
        train_plan = transport_plan(config.flow_steps, self.sampler, stochastic=True)
        cut = gradient_cut(config.flow_steps, config.tail_steps)
        self.prefix_plan, self.tail_plan = train_plan[:cut], train_plan[cut:]
        # Straightening times t ~ U[0, (K-L)/K]: the ODE prefix interval (Sec. 4.4).
        self.prefix_end = self.sampler.prefix_end

    @property
    def alpha(self) -> torch.Tensor:
        """The temperature exp(log_alpha)."""
        return self.log_alpha.exp()

    def _sample(
        self, obs: torch.Tensor, u_cut: torch.Tensor, u0: torch.Tensor, fields: VelocityFields | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The tail of the hybrid sampler from the detached prefix state ``u_cut``.

        Returns the action, its surrogate log-likelihood in action space, the end state
        u_K, and the first tail velocity. The log-likelihood is the tail transitions minus
        log|det d a / d u_K| (the tail-only accounting, the default), plus log N(u0) with
        ``--surrogate-u0`` (the paper's Eq. surrogate_logp). ``fields``: the update's
        compute (default: the fp32 modules).
        """
        eps = torch.randn(len(self.tail_plan), *u_cut.shape, device=self.device)
        fields = fields or self.fields
        u_end, tail_log_prob, first_velocity = stochastic_tail(fields, obs, u_cut, self.tail_plan, eps)
        log_prob = tail_log_prob - squash_log_det(u_end, self.action_scale)
        if self.config.surrogate_u0:  # the paper's accounting; the default (tail-only) leaves it out
            log_prob = log_prob + standard_normal_log_prob(u0)
        return squash(u_end, self.action_scale, self.action_bias), log_prob, u_end, first_velocity

    @torch.no_grad()
    def explore(self, obs: np.ndarray) -> np.ndarray:
        """One action from the full stochastic hybrid sampler (acting while training), on
        one thread (batch 1: ``training.algo.numerics.one_thread``)."""
        with self._small_work(1):
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
            u0 = torch.randn(1, self.act_dim, device=self.device)
            u_cut = integrate(self.fields, obs_t, u0, self.prefix_plan)
            action, _, _, _ = self._sample(obs_t, u_cut, u0)
            # tanh * scale + bias can round one ulp out of an asymmetric box: clip to it, as the
            # exported graph does (a symmetric box's actions are exact, so there it changes nothing).
            action = torch.clamp(action, self.action_low, self.action_high)
            return action[0].cpu().numpy()

    @torch.no_grad()
    def act(self, obs: np.ndarray, n_steps: int, n_candidates: int) -> np.ndarray:
        """Evaluation action (Sec. 4.5): tail dropped, ``n_steps`` of transport, best of N."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(-1, self.obs_dim)
        with self._small_work(obs_t.shape[0] * n_candidates):
            noise = torch.randn(obs_t.shape[0], n_candidates, self.act_dim, device=self.device)
            plan = transport_plan(n_steps, self.sampler, stochastic=False)
            fields, critic = self.fields, self.critic
            actions, _ = select_actions(fields, critic, obs_t, noise, plan, self.action_scale, self.action_bias)
            return actions.cpu().numpy().reshape(np.shape(obs)[:-1] + (self.act_dim,))

    def _small_work(self, rows: int):
        """One CPU thread for calls of at most ``SMALL_ROWS`` rows (no-op on CUDA)."""
        if self.device.type == "cpu" and rows <= SMALL_ROWS:
            return one_thread()
        return contextlib.nullcontext()

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One TRFP update (Algorithm 1, lines 6-12); returns detached metrics."""
        cfg, n, compute = self.config, batch.obs.shape[0], self.compute

        # The deterministic prefix of s (actor loss) and s' (critic target) in one pass;
        # it carries no gradient (Sec. 4.3), and it is also the straightening target's
        # prefix, so nothing is rolled out twice.
        with torch.no_grad():
            obs_both = torch.cat([batch.obs, batch.next_obs])
            u0_both = torch.randn(2 * n, self.act_dim, device=self.device)
            u_cut_both = integrate(compute.fields, obs_both, u0_both, self.prefix_plan)
            u0, next_u0 = u0_both[:n], u0_both[n:]
            u_cut, next_u_cut = u_cut_both[:n], u_cut_both[n:]

            # Critic target with the surrogate log-likelihood (line 7).
            next_action, next_log_prob, _, _ = self._sample(batch.next_obs, next_u_cut, next_u0, compute.fields)
            target = losses.soft_bellman_target(
                batch.reward,
                batch.terminated,
                compute.critic_target(batch.next_obs, next_action),
                next_log_prob,
                self.alpha,
                cfg.gamma,
            )

        # Critics (line 7) and their targets (line 8).
        critic_loss, metrics = losses.critic_loss(compute.critic, batch.obs, batch.action, target)
        self._zero_grad(self.critic_opt, compute.critic)
        critic_loss.backward()
        self._step(self.critic_opt, compute.critic)
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._online_params, cfg.tau)
        if compute is not self.modules:
            compute.critic_target.refresh()

        # Actor: truncated RL loss through the tail (line 9) plus straightening (line 10).
        # With a separate prefix the two terms reach disjoint networks: L_trunc trains
        # v_sde alone and L_fm trains v_ode alone, each through its own optimizer.
        total, log_prob, actor_metrics = self.actor_loss(batch.obs, u0, u_cut)
        metrics.update(actor_metrics)
        self._zero_grad(self.actor_opt, compute.fields.sde)
        if self.ode_opt is not None:
            self._zero_grad(self.ode_opt, compute.fields.ode)
        total.backward()
        self._step(self.actor_opt, compute.fields.sde)
        if self.ode_opt is not None:
            self._step(self.ode_opt, compute.fields.ode)

        # Temperature (line 12).
        alpha_loss, alpha_metrics = losses.alpha_loss(self.log_alpha, log_prob, self.target_entropy)
        metrics.update(alpha_metrics)
        self.log_alpha.grad = None  # alpha_opt.zero_grad() costs ~90 us of Python for one scalar
        alpha_loss.backward()
        adam_step(self.alpha_opt)

        metrics.update({"train/alpha": self.alpha.detach(), "train/log_prob": log_prob.detach().mean()})
        return metrics

    @staticmethod
    def _zero_grad(optimizer: torch.optim.Optimizer, network) -> None:
        """Clear the gradients a backward will accumulate into: the fp32 parameters'; a
        bf16 twin's are cleared by ``grads_to_masters``, which overwrites the masters'."""
        if not isinstance(network, Bf16Copy):
            optimizer.zero_grad(set_to_none=True)

    def _step(self, optimizer: torch.optim.Optimizer, network) -> None:
        """An optimizer step on the fp32 masters; with bf16 compute, the working copies'
        gradients go to the masters first and the copies are refreshed after."""
        if isinstance(network, Bf16Copy):
            network.grads_to_masters()
            adam_step(optimizer)
            network.refresh()
        else:
            adam_step(optimizer)

    def actor_loss(
        self, obs: torch.Tensor, u0: torch.Tensor, u_cut: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """L_total = L_trunc + lambda_fm L_fm (Eq. actor_total) from the prefix state ``u_cut``.

        Returns the total loss, the surrogate log-likelihood of the sampled actions (for
        alpha) and metrics.
        """
        (rl_loss, metrics), fm, log_prob = self.actor_loss_terms(obs, u0, u_cut, self.compute)
        total = rl_loss
        if fm is not None:
            fm_loss, fm_metrics = fm
            total = total + self.config.fm_weight * fm_loss
            metrics = metrics | fm_metrics
        return total, log_prob, metrics

    def actor_loss_terms(
        self, obs: torch.Tensor, u0: torch.Tensor, u_cut: torch.Tensor, compute: UpdateNetworks | None = None
    ) -> tuple[tuple[torch.Tensor, dict], tuple[torch.Tensor, dict] | None, torch.Tensor]:
        """L_trunc (Eq. trunc_obj) and L_fm (Eq. lfm, None when straightening is off), unweighted,
        each as ``(loss, metrics)``; also the surrogate log-likelihood of the sampled actions.
        ``compute``: the networks to run (default: the fp32 modules).
        """
        cfg, compute = self.config, compute or self.modules
        u_cut = u_cut.detach()  # truncated gradient: nothing flows into the prefix (Sec. 4.3)
        action, log_prob, _, first_velocity = self._sample(obs, u_cut, u0, compute.fields)
        rl = losses.truncated_actor_loss(self.alpha, log_prob, compute.critic(obs, action, detach=True))
        if not (cfg.straightening and cfg.fm_weight > 0):
            return rl, None, log_prob
        with torch.no_grad():
            # Noise-free rollout from the same u0: the prefix (shared) and the tail with
            # eps = 0, whose first step has the velocity the stochastic tail just used.
            first = self.tail_plan[0]
            u_target = u_cut + (first.t1 - first.t0) * first_velocity
            u_target = integrate(compute.fields, obs, u_target, self.tail_plan[1:])
        t = torch.rand(obs.shape[0], 1, device=self.device) * self.prefix_end
        return rl, losses.straightening_loss(compute.fields.ode, obs, u0, u_target, t), log_prob

    def state_dict(self) -> dict:
        """Everything needed to continue training (networks, optimizers, alpha)."""
        state = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
        }
        if self.ode_actor is not None:
            state.update(ode_actor=self.ode_actor.state_dict(), ode_opt=self.ode_opt.state_dict())
        return state

    def load_state_dict(self, state: dict) -> None:
        """Inverse of ``state_dict``."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        load_optimizer(self.actor_opt, state["actor_opt"])
        load_optimizer(self.critic_opt, state["critic_opt"])
        load_optimizer(self.alpha_opt, state["alpha_opt"])
        if self.ode_actor is not None:
            self.ode_actor.load_state_dict(state["ode_actor"])
            load_optimizer(self.ode_opt, state["ode_opt"])
        self.refresh_compute()

    def refresh_compute(self) -> None:
        """bf16 working copies made anew from the fp32 masters (after loading weights)."""
        c = self.compute
        for network in {c.fields.ode, c.fields.sde, c.critic, c.critic_target}:
            if isinstance(network, Bf16Copy):
                network.refresh()
