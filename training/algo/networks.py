"""Networks: the flow actor v(s, u, t) with its sigma head, and the twin critics."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from training.algo.kernels import compiled_kernels

# Log-sigma of the stochastic tail is squashed smoothly into this range (SAC-family code).
LOG_SIGMA_MIN, LOG_SIGMA_MAX = -5.0, 2.0
# Fourier frequencies of the time features: [t, sin(w t), cos(w t)] with w = pi * 2^j.
TIME_FREQUENCIES = tuple(math.pi * 2.0**j for j in range(8))


class _MishFunction(torch.autograd.Function):
    """Mish with a hand-written backward: 2.4x faster than eager ``F.mish`` (fwd + bwd) here.

    With T = tanh(softplus(x)): mish(x) = x T and mish'(x) = T + x (1 - T^2) sigmoid(x).
    Only T is kept for the backward, which runs in place.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        t = torch.nn.functional.softplus(x).tanh_()
        ctx.save_for_backward(x, t)
        return x * t

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        x, t = ctx.saved_tensors
        slope = torch.addcmul(torch.ones_like(t), t, t, value=-1.0)  # 1 - T^2
        return slope.mul_(x).mul_(torch.sigmoid(x)).add_(t).mul_(grad)


def _mish_no_grad(x: torch.Tensor) -> torch.Tensor:
    # One exp instead of softplus and tanh: with e = exp(x), n = e (e + 2),
    # tanh(softplus(x)) = n / (n + 2); mish(x) == x in fp32 beyond x = 20.
    # In place after the first op: 84 against 107 us on 512x256 here.
    e = torch.clamp(x, max=20.0).exp_()
    n = e.add(2.0).mul_(e)
    return n.div_(n + 2.0).mul_(x)


def _kernels_for(x: torch.Tensor):
    """The compiled kernels for ``x`` (CPU tensors only), or None."""
    return compiled_kernels() if x.device.type == "cpu" else None


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish activation, x * tanh(softplus(x)): the compiled kernel on CPU where it could
    be built (one pass forward and one backward in fp32 registers, as a C++ autograd
    function), else the cheapest eager path (no graph when no gradient is needed)."""
    kernel = _kernels_for(x)
    if kernel is not None:
        return kernel.mish_autograd(x)  # records no graph where no gradient is needed
    if torch.is_grad_enabled() and x.requires_grad:
        return _MishFunction.apply(x)
    return _mish_no_grad(x)


class Mish(nn.Module):
    """Module wrapper of the fast ``mish``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply Mish elementwise."""
        return mish(x)


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """Linear layers with Mish between them (none after the last)."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), Mish()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def run_mlp(layers: list[nn.Linear], x: torch.Tensor) -> torch.Tensor:
    """Linear layers with Mish between them; the input is cast to the weights' dtype and
    the output comes back as fp32 (bf16 weights under ``--precision bf16``: the whole
    network in bf16, the time features, computed before, in fp32), or as fp64 for fp64
    weights (the float64 copy that the export's parity check takes as its reference). On CPU, one call of the
    compiled ``mlp_forward`` where it is built (the same ops without the Python between)."""
    kernels = _kernels_for(x)
    if kernels is not None:
        return kernels.mlp_forward(x, [layer.weight for layer in layers], [layer.bias for layer in layers])
    x = x.to(layers[0].weight.dtype)
    last = len(layers) - 1
    for i, layer in enumerate(layers):
        x = F.linear(x, layer.weight, layer.bias)
        if i < last:
            x = mish(x)
    return as_output(x)


def as_output(x: torch.Tensor) -> torch.Tensor:
    """A network's output dtype: fp32, except fp64 stays fp64 (the parity reference)."""
    return x if x.dtype == torch.float64 else x.float()


def time_features(t: torch.Tensor, frequencies: torch.Tensor) -> torch.Tensor:
    """``t`` of shape [B, 1] -> [B, 1 + 2 * len(frequencies)] Fourier features.

    A small MLP tells the few sampler times apart far better from these than from raw t.
    """
    wt = t * frequencies
    return torch.cat([t, torch.sin(wt), torch.cos(wt)], dim=-1)


def actor_input_dim(obs_dim: int, act_dim: int) -> int:
    """Width of the actor's input ``[obs, u, t, sin(w t), cos(w t)]``."""
    return obs_dim + act_dim + 1 + 2 * len(TIME_FREQUENCIES)


class FlowActor(nn.Module):
    """A time-conditioned velocity field v(s, u, t) (paper Sec. 4.1).

    Input ``[obs, u, time_features(t, TIME_FREQUENCIES)]``; output a velocity ``v`` and,
    with ``sigma_head``, a noise scale ``sigma`` for the stochastic tail (v_sde). Without
    it the network is a v_ode: velocity only, and ``forward`` returns ``None`` for sigma.
    With a shared prefix one network is both fields: ``sigma`` is used only on tail steps,
    the straightening loss shapes ``v`` on the prefix times and the RL loss the tail times.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], sigma_head: bool = True):
        super().__init__()
        self.obs_dim, self.act_dim, self.sigma_head = obs_dim, act_dim, sigma_head
        out_dim = 2 * act_dim if sigma_head else act_dim
        self.net = mlp(actor_input_dim(obs_dim, act_dim), hidden, out_dim)
        self.register_buffer("frequencies", torch.tensor(TIME_FREQUENCIES), persistent=False)
        self._time_feature_rows: dict[tuple, torch.Tensor] = {}  # _grid_time_features' cache

    def linear_layers(self) -> list[nn.Linear]:
        """The affine layers in order (Mish between them, none after the last): the layout
        that the ONNX graph builder, the weight loader and the FLOP count read."""
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def forward(
        self, obs: torch.Tensor, u: torch.Tensor, t: torch.Tensor | float
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Return ``(velocity, log_sigma)``; log_sigma is None without a sigma head.

        ``t`` is [B, 1], or one float time for every row: the sampler's grid times, whose
        features are computed once and kept (4 ops less per evaluation, ~50 per update).
        """
        if isinstance(t, float):
            features = self._grid_time_features(t, u).expand(u.shape[0], -1)
        else:
            features = time_features(t, self.frequencies)
        out = run_mlp(self.linear_layers(), torch.cat([obs, u, features], dim=-1))
        if not self.sigma_head:
            return out, None
        # Contiguous halves: elementwise ops on the strided [B, A] views of ``out`` take
        # torch's slow path (tanh on [512, 3]: 34 against 3 us here).
        velocity, raw = (half.contiguous() for half in out.split(self.act_dim, dim=-1))
        log_sigma = LOG_SIGMA_MIN + 0.5 * (LOG_SIGMA_MAX - LOG_SIGMA_MIN) * (torch.tanh(raw) + 1.0)
        return velocity, log_sigma

    def _grid_time_features(self, t: float, like: torch.Tensor) -> torch.Tensor:
        """``time_features`` of one time as a [1, F] row, cached per (t, dtype, device)."""
        cache = self._time_feature_rows
        key = (t, like.dtype, like.device)
        row = cache.get(key)
        if row is None:
            with torch.no_grad():
                row = time_features(torch.full((1, 1), t, dtype=like.dtype, device=like.device), self.frequencies)
            if len(cache) < 256:  # the grid times of a few step counts; never unbounded
                cache[key] = row
        return row


class VelocityFields:
    """The sampler's two fields: v_ode on prefix steps, v_sde on tail steps (Sec. 4.1).

    With a shared prefix (``ode is sde``) one network is both, as built first; with a
    separate prefix v_ode is its own velocity-only network (Sec. 4.3's decoupling).
    """

    def __init__(self, ode, sde):
        self.ode, self.sde = ode, sde

    @classmethod
    def of(cls, actor) -> VelocityFields:
        """``actor`` itself if it is a ``VelocityFields``, else one network for both fields."""
        return actor if isinstance(actor, VelocityFields) else cls(actor, actor)

    def at(self, step):
        """The field that integrates ``step`` (``model_format.Step.prefix``)."""
        return self.ode if step.prefix else self.sde

    @property
    def separate(self) -> bool:
        """Whether v_ode is a network of its own."""
        return self.ode is not self.sde


class TwinCritic(nn.Module):
    """Two Q networks evaluated as one batched network (one bmm per layer, not two).

    Weights are stacked as [2, in, out]; ``forward`` returns [2, B] (q1, q2).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        sizes = (obs_dim + act_dim, *hidden, 1)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # nn.Linear's default init, drawn independently for each of the two critics.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(2, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(2, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """Q-values [2, B]; ``detach`` uses the weights as constants (actor loss)."""
        x = torch.cat([obs, action], dim=-1)
        kernels = _kernels_for(x)
        if kernels is not None:  # the same ops as below in one compiled call
            return kernels.twin_forward(x, list(self.weights), list(self.biases), detach)
        # In the weights' dtype (bf16 under --precision bf16), the output back in fp32.
        x = x.to(self.weights[0].dtype).unsqueeze(0).expand(2, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if detach:
                w, b = w.detach(), b.detach()
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = mish(x)
        return as_output(x.squeeze(-1))
