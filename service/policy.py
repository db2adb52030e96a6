"""Acting with a model folder through ONNX Runtime, without torch.

Deterministic requests (the paper's evaluation, tail dropped) run ``policy.onnx``: the
whole sampler and the Q-guided selection in one ONNX Runtime call. Stochastic requests
drive the one-step graph ``actor.onnx`` in numpy through the full hybrid sampler and
score the candidates with ``critic.onnx``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from model_format import (
    ACTOR_FILE,
    CRITIC_FILE,
    POLICY_FILE,
    ModelCard,
    Step,
    actor_evaluations,
    card_fingerprint,
    load_card,
    transport_plan,
)


@dataclass(frozen=True)
class Actions:
    """What one call of ``OnnxPolicy.act`` returns."""

    actions: np.ndarray  # [B, A], inside the action box
    q_values: np.ndarray  # [B], min(q1, q2) of the chosen candidates
    nfe: int  # actor evaluations per action, all candidates counted


def session_options(threads: int) -> ort.SessionOptions:
    """Small explicit thread pools: spinning threads slow everything on a small machine."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    return options


def draw_noise(
    seed: int | None, batch: int, candidates: int, act_dim: int, tail_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Base noise u0 [B, N, A] and tail noise [n_tail, B, N, A], float32.

    With a seed, row ``i`` draws from ``seed + i``, so a batch gives the same actions as
    single requests with seeds ``seed, seed + 1, ...``.
    """
    if seed is None:
        rng = np.random.default_rng()
        u0 = rng.standard_normal((batch, candidates, act_dim), dtype=np.float32)
        eps = rng.standard_normal((tail_steps, batch, candidates, act_dim), dtype=np.float32)
        return u0, eps
    u0 = np.empty((batch, candidates, act_dim), np.float32)
    eps = np.empty((tail_steps, batch, candidates, act_dim), np.float32)
    for i in range(batch):
        rng = np.random.default_rng(seed + i)
        u0[i] = rng.standard_normal((candidates, act_dim), dtype=np.float32)
        eps[:, i] = rng.standard_normal((tail_steps, candidates, act_dim), dtype=np.float32)
    return u0, eps


class OnnxPolicy:
    """One model folder, loaded once; ``act`` is safe to call from many threads."""

    def __init__(self, folder: Path | str, threads: int = 1):
        self.folder = Path(folder)
        self.fingerprint = card_fingerprint(self.folder)
        self.card: ModelCard = load_card(self.folder)  # checks every file's sha256
        options = session_options(threads)
        providers = ["CPUExecutionProvider"]
        self.actor = ort.InferenceSession(str(self.folder / ACTOR_FILE), options, providers=providers)
        self.critic = ort.InferenceSession(str(self.folder / CRITIC_FILE), options, providers=providers)
        self.policy = ort.InferenceSession(str(self.folder / POLICY_FILE), options, providers=providers)
        low = np.asarray(self.card.action.low, np.float32)
        high = np.asarray(self.card.action.high, np.float32)
        self.low, self.high = low, high
        self.scale, self.bias = (high - low) / 2, (high + low) / 2

    @property
    def name(self) -> str:
        """The name it is served under: its folder's name."""
        return self.folder.name

    def plan(self, steps: int, deterministic: bool) -> list[Step]:
        """The sampler steps of a request (``model_format.transport_plan``)."""
        return transport_plan(steps, self.card.sampler, stochastic=not deterministic)

    def noise(
        self, batch: int, steps: int, candidates: int, deterministic: bool, seed: int | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The base and tail noise one request draws (``draw_noise``)."""
        n_tail = sum(s.noisy for s in self.plan(steps, deterministic))
        return draw_noise(seed, batch, candidates, self.card.act_dim, n_tail)

    def act(
        self, obs: np.ndarray, steps: int, candidates: int, deterministic: bool = True, seed: int | None = None
    ) -> Actions:
        """Actions for a batch of observations [B, obs_dim] (float32, already validated)."""
        u0, eps = self.noise(obs.shape[0], steps, candidates, deterministic, seed)
        return self.act_with_noise(obs, u0, eps, steps, deterministic)

    def act_with_noise(
        self, obs: np.ndarray, u0: np.ndarray, eps: np.ndarray, steps: int, deterministic: bool
    ) -> Actions:
        """Actions from given noise: u0 [B, N, A], tail noise eps [n_tail, B, N, A]."""
        plan = self.plan(steps, deterministic)
        if deterministic:
            actions, q = self.policy.run(None, {"obs": obs, "noise": u0, "steps": np.array(steps, np.int64)})
        else:
            actions, q = self.sample_with_step_graph(obs, u0, plan, eps)
        return Actions(actions, q, actor_evaluations(plan) * u0.shape[1])

    def velocity_sigma(self, obs: np.ndarray, u: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """One evaluation of ``actor.onnx`` at time ``t`` for every row."""
        t_col = np.full((u.shape[0], 1), t, np.float32)
        velocity, sigma = self.actor.run(None, {"obs": obs, "u": u, "t": t_col})
        return velocity, sigma

    def sample_with_step_graph(
        self, obs: np.ndarray, noise: np.ndarray, plan: list[Step], tail_noise: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The sampler driven step by step in numpy, then Q-guided selection.

        ``noise`` [B, N, A] holds the candidates' u0; noisy steps of ``plan`` add
        ``sigma * tail_noise[k]`` (Eq. hybrid_transition).
        """
        batch, n_cand, act_dim = noise.shape
        obs_rep = np.repeat(obs, n_cand, axis=0)
        u = noise.reshape(batch * n_cand, act_dim)
        k = 0
        for step in plan:
            dt = np.float32(step.t1 - step.t0)
            velocity, sigma = self.velocity_sigma(obs_rep, u, step.t0)
            if step.second_order:
                v_end, _ = self.velocity_sigma(obs_rep, u + dt * velocity, step.t1)
                velocity = np.float32(0.5) * (velocity + v_end)
            u = u + dt * velocity
            if step.noisy:
                u = u + sigma * tail_noise[k].reshape(batch * n_cand, act_dim)
                k += 1
        actions = np.clip(np.tanh(u) * self.scale + self.bias, self.low, self.high)
        q1, q2 = self.critic.run(None, {"obs": obs_rep, "action": actions.astype(np.float32)})
        q = np.minimum(q1, q2).reshape(batch, n_cand)
        best = q.argmax(axis=1)
        rows = np.arange(batch)
        return actions.reshape(batch, n_cand, act_dim)[rows, best].astype(np.float32), q[rows, best]
