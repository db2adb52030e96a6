"""The contract's runtime: acting with a model folder through ONNX Runtime, without torch.

Every consumer acts through ``OnnxPolicy``: the service, ``training.evaluate`` and the
figure tools. It needs numpy and onnxruntime, which ``model_format`` itself (the card and
the step rule) does not import.

Deterministic requests (the paper's evaluation, tail dropped) run ``policy.onnx``: the
whole sampler and the Q-guided selection in one ONNX Runtime call. Stochastic requests
drive the one-step graph ``actor.onnx`` in numpy through the full hybrid sampler and
score the candidates with ``critic.onnx``.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from model_format import (
    ACTOR_FILE,
    CRITIC_FILE,
    ONNX_FILES,
    POLICY_FILE,
    PREFIX_ACTOR_FILE,
    ModelCard,
    ModelFolderError,
    Step,
    actor_evaluations,
    read_verified,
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
    # Trained critics underflow into subnormals (see training.algo.numerics); flushing them
    # measured 8.4 -> 6.9 ms per 256-observation call of the shipped Walker2d-v5 policy.
    options.add_session_config_entry("session.set_denormal_as_zero", "1")
    options.log_severity_level = 3
    return options


_UNSEEDED: dict[int, np.random.Generator] = {}


def unseeded_rng() -> np.random.Generator:
    """One generator per process for the seeds of unseeded requests (a fresh one per
    request costs ~40 us of OS entropy; keyed by pid so forked workers do not share a
    stream). numpy's bit generators hold a lock, so threads may share it."""
    pid = os.getpid()
    if pid not in _UNSEEDED:
        _UNSEEDED[pid] = np.random.default_rng()
    return _UNSEEDED[pid]


# The seed -> noise rule (docs/model-format.md, "How the service turns a seed into noise"):
# SplitMix64 (Steele, Lea and Flood 2014; Vigna's splitmix64.c) is counter based, so the
# c-th number of every row of a batch is computed at once, and it is a few lines of
# 64-bit integer arithmetic in any language.
SPLITMIX_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_TWO_TO_MINUS_32 = 2.0**-32
_U64 = 2**64


_OFFSETS: dict[int, np.ndarray] = {}  # count -> (1..count) * gamma, the per-output offsets


def _offsets(count: int) -> np.ndarray:
    offsets = _OFFSETS.get(count)
    if offsets is None:
        offsets = np.arange(1, count + 1, dtype=np.uint64) * SPLITMIX_GAMMA
        offsets.flags.writeable = False
        if len(_OFFSETS) < 256:  # a few (candidates, act_dim, tail) shapes in practice
            _OFFSETS[count] = offsets
    return offsets


def splitmix64(seeds: np.ndarray, count: int) -> np.ndarray:
    """The first ``count`` outputs of SplitMix64 started from each seed: [len(seeds), count]
    uint64, output c = mix(seed + (c + 1) * gamma) (all arithmetic modulo 2**64)."""
    # In place, the offsets cached: a single request's noise is a few dozen numbers, where
    # each numpy call's ~1 us, not the arithmetic, is the cost.
    z = seeds[:, None] + _offsets(count)
    z ^= z >> np.uint64(30)
    z *= _MIX1
    z ^= z >> np.uint64(27)
    z *= _MIX2
    z ^= z >> np.uint64(31)
    return z


# 2 pi / 2**32: the angle is lo * this, bit for bit 2 pi * (lo / 2**32) (a power of two
# scales exactly), one numpy call fewer.
_ANGLE_PER_WORD = 2.0 * np.pi * _TWO_TO_MINUS_32


def standard_normals(words: np.ndarray) -> np.ndarray:
    """One standard normal per 64-bit word, by Box-Muller's cosine branch, rounded to float32.

    The high 32 bits give u1 = (hi + 1) / 2**32 in (0, 1] (log never sees 0), the low 32
    bits u2 = lo / 2**32 in [0, 1); z = sqrt(-2 ln u1) cos(2 pi u2), in float64. The cosine
    branch alone is exactly normal (radius and angle are independent); |z| <= 6.66.
    """
    radius = (words >> np.uint64(32)).astype(np.float64)
    radius += 1.0
    radius *= _TWO_TO_MINUS_32
    np.log(radius, out=radius)
    radius *= -2.0
    np.sqrt(radius, out=radius)
    angle = (words & np.uint64(0xFFFFFFFF)).astype(np.float64)
    angle *= _ANGLE_PER_WORD
    np.cos(angle, out=angle)
    radius *= angle
    return radius.astype(np.float32)


def draw_noise(
    seed: int | None, batch: int, candidates: int, act_dim: int, tail_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Base noise u0 [B, N, A] and tail noise [n_tail, B, N, A], float32.

    Row ``i`` takes the first ``N * A * (1 + n_tail)`` numbers of SplitMix64 started from
    ``(seed + i) mod 2**64``: u0[i] in (candidate, dim) order, then the tail steps' noise
    in (step, candidate, dim) order. So a batch with seed S gives the same actions as
    single requests with seeds S, S + 1, ... Without a seed, S is drawn from the process
    generator and the same rule applies.
    """
    if seed is None:
        # The generator's next raw 64-bit word: what integers(0, 2**64, uint64) returns,
        # without its ~2 us of argument handling.
        seed = unseeded_rng().bit_generator.random_raw()
    per_row = candidates * act_dim
    rows = np.arange(batch, dtype=np.uint64)
    rows += np.uint64(seed % _U64)
    normals = standard_normals(splitmix64(rows, per_row * (1 + tail_steps)))
    if not tail_steps:  # deterministic: no tail, and no slicing of an empty one
        return normals.reshape(batch, candidates, act_dim), np.empty((0, batch, candidates, act_dim), np.float32)
    u0 = normals[:, :per_row].reshape(batch, candidates, act_dim)
    eps = normals[:, per_row:].reshape(batch, tail_steps, candidates, act_dim).transpose(1, 0, 2, 3)
    return u0, np.ascontiguousarray(eps)


# Calls with at least this many actor evaluations (rows x candidates x steps) use the
# wide sessions: a second thread pays off on large calls and costs ~0.1 ms on small ones.
WIDE_MIN_WORK = 256


@dataclass(frozen=True)
class Sessions:
    """One ONNX Runtime session per graph of a model folder."""

    actor: ort.InferenceSession
    critic: ort.InferenceSession
    policy: ort.InferenceSession
    prefix_actor: ort.InferenceSession | None = None  # v_ode of a separate prefix network

    @classmethod
    def load(cls, graphs: dict[str, bytes], threads: int, separate_prefix: bool = False) -> Sessions:
        """A folder's graphs (their checked bytes: ``read_verified``), each with ``threads``
        intra-op threads."""
        options, providers = session_options(threads), ["CPUExecutionProvider"]
        files = (ACTOR_FILE, CRITIC_FILE, POLICY_FILE, PREFIX_ACTOR_FILE) if separate_prefix else ONNX_FILES
        sessions = []
        for name in files:
            try:
                sessions.append(ort.InferenceSession(graphs[name], options, providers=providers))
            except Exception as exc:  # ONNX Runtime's own kinds: InvalidProtobuf, Fail, ...
                raise ModelFolderError(f"{name}: ONNX Runtime cannot load it ({type(exc).__name__})") from None
        return cls(*sessions)

    def check_shapes(self, card: ModelCard) -> None:
        """Raise ``ModelFolderError`` where a graph's input widths disagree with the card's
        ``obs_dim`` / ``act_dim`` (a card edited by hand, or another model's graph)."""
        widths = {"obs": card.obs_dim, "u": card.act_dim, "action": card.act_dim, "noise": card.act_dim}
        for field in dataclasses.fields(self):
            session = getattr(self, field.name)
            for tensor in session.get_inputs() if session is not None else ():
                want, got = widths.get(tensor.name), tensor.shape[-1] if tensor.shape else None
                if want is not None and isinstance(got, int) and got != want:
                    raise ModelFolderError(
                        f"the {field.name} graph takes {tensor.name} of width {got}; the card says {want}"
                    )


class OnnxPolicy:
    """One model folder, loaded once; ``act`` is safe to call from many threads.

    ``threads`` intra-op threads serve small calls; with ``wide_threads`` larger, a second
    set of sessions with that many threads serves calls of ``WIDE_MIN_WORK`` or more.
    """

    def __init__(self, folder: Path | str, threads: int = 1, wide_threads: int | None = None):
        self.folder = Path(folder)
        # Each file read once, checked, and loaded from those bytes: a folder rewritten
        # while it loads cannot give the card of one version and a graph of another.
        verified = read_verified(self.folder)
        self.fingerprint: str = verified.fingerprint
        self.card: ModelCard = verified.card
        separate = self.card.sampler.prefix_network == "separate"
        self.narrow = Sessions.load(verified.graphs, threads, separate)
        self.narrow.check_shapes(self.card)
        wide = wide_threads and wide_threads > threads
        self.wide = Sessions.load(verified.graphs, wide_threads, separate) if wide else self.narrow
        self.actor, self.critic, self.policy = self.narrow.actor, self.narrow.critic, self.narrow.policy
        low = np.asarray(self.card.action.low, np.float32)
        high = np.asarray(self.card.action.high, np.float32)
        self.low, self.high = low, high
        self.scale, self.bias = (high - low) / 2, (high + low) / 2
        self._plans: dict[tuple[int, bool], list[Step]] = {}

    @property
    def name(self) -> str:
        """The name it is served under: its folder's name."""
        return self.folder.name

    def plan(self, steps: int, deterministic: bool) -> list[Step]:
        """The sampler steps of a request (``model_format.transport_plan``), made once per
        setting (a request asks for it several times; the card never changes)."""
        key = (steps, deterministic)
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = transport_plan(steps, self.card.sampler, stochastic=not deterministic)
        return plan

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
        nfe = actor_evaluations(plan) * u0.shape[1]
        sessions = self.wide if obs.shape[0] * nfe >= WIDE_MIN_WORK else self.narrow
        if deterministic and self.card.policy_graph_plans(steps):
            actions, q = sessions.policy.run(None, {"obs": obs, "noise": u0, "steps": np.array(steps, np.int64)})
        else:
            actions, q = self.sample_with_step_graph(obs, u0, plan, eps, sessions)
        return Actions(actions, q, nfe)

    def velocity_sigma(
        self, obs: np.ndarray, u: np.ndarray, t: float, sessions: Sessions | None = None, prefix: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One evaluation of the field at time ``t`` for every row.

        ``prefix``: the evaluation belongs to a prefix step, which a separate prefix
        network (``prefix_actor.onnx``, velocity only: sigma is None) integrates;
        otherwise ``actor.onnx``.
        """
        sessions = sessions or self.narrow
        t_col = np.full((u.shape[0], 1), t, np.float32)
        feed = {"obs": obs, "u": u, "t": t_col}
        if prefix and sessions.prefix_actor is not None:
            (velocity,) = sessions.prefix_actor.run(None, feed)
            return velocity, None
        velocity, sigma = sessions.actor.run(None, feed)
        return velocity, sigma

    def sample_with_step_graph(
        self,
        obs: np.ndarray,
        noise: np.ndarray,
        plan: list[Step],
        tail_noise: np.ndarray | None = None,
        sessions: Sessions | None = None,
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
            velocity, sigma = self.velocity_sigma(obs_rep, u, step.t0, sessions, step.prefix)
            if step.second_order:
                v_end, _ = self.velocity_sigma(obs_rep, u + dt * velocity, step.t1, sessions, step.prefix)
                velocity = np.float32(0.5) * (velocity + v_end)
            u = u + dt * velocity
            if step.noisy:
                u = u + sigma * tail_noise[k].reshape(batch * n_cand, act_dim)
                k += 1
        actions = np.clip(np.tanh(u) * self.scale + self.bias, self.low, self.high)
        q1, q2 = (sessions or self.narrow).critic.run(None, {"obs": obs_rep, "action": actions.astype(np.float32)})
        q = np.minimum(q1, q2).reshape(batch, n_cand)
        best = q.argmax(axis=1)
        rows = np.arange(batch)
        return actions.reshape(batch, n_cand, act_dim)[rows, best].astype(np.float32), q[rows, best]
