"""Adam for the update: PyTorch's fused kernel, called without ``Optimizer.step``'s
Python bookkeeping.

An update takes three optimizer steps (critic, actor, alpha; four with a separate
v_ode), and ``torch.optim.Adam.step`` spends Python time around the fused kernel in each
(grouping tensors by device and dtype, hooks, state checks). ``adam_step`` makes the same
kernel call on the optimizer's own state: same update, same rounding, and the state dict
is torch's own, so checkpoints load either way. Measured on a one-thread bf16 Hopper-v5
update: 21.24 -> 20.58 ms (docs/benchmarks.md).
"""

from __future__ import annotations

import torch


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel (one pass over all parameters): on CPU, where the
    default is a per-parameter loop of ~15 ops each, it cut a Hopper-v5 update from 24.5
    to 22.1 ms (docs/benchmarks.md). Same update rule, same state, other rounding."""
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(params, lr=lr, fused=fused or None)


def load_optimizer(optimizer: torch.optim.Optimizer, state: dict) -> None:
    """``load_state_dict``, keeping this optimizer's kernel choice: torch takes every group
    setting from the saved state, so a checkpoint from before fused Adam would unfuse it."""
    kernels = [(group.get("fused"), group.get("foreach")) for group in optimizer.param_groups]
    optimizer.load_state_dict(state)
    for group, (fused, foreach) in zip(optimizer.param_groups, kernels):
        group["fused"], group["foreach"] = fused, foreach


def _direct_groups(optimizer: torch.optim.Optimizer) -> list[tuple[dict, list, list]] | None:
    """Each param group's ``(group, params with a gradient, their states)`` when
    ``adam_step`` may call the fused kernel itself: a fused CPU Adam with float
    hyperparameters, no AMSGrad/maximize/weight decay, one dtype per group and state for
    every parameter with a gradient (the first step, which creates it, goes through
    torch); else None."""
    if not isinstance(optimizer, torch.optim.Adam) or _has_step_hooks(optimizer):
        return None
    groups = []
    for group in optimizer.param_groups:
        if not group.get("fused") or group["amsgrad"] or group["maximize"] or group["weight_decay"]:
            return None
        if group.get("decoupled_weight_decay") or any(isinstance(group[k], torch.Tensor) for k in ("lr", "betas")):
            return None
        params = [p for p in group["params"] if p.grad is not None]
        states = [optimizer.state.get(p, {}) for p in params]
        if len({p.dtype for p in params}) > 1 or any(p.device.type != "cpu" for p in params):
            return None
        if any("exp_avg" not in state for state in states):
            return None
        groups.append((group, params, states))
    return groups


def _has_step_hooks(optimizer: torch.optim.Optimizer) -> bool:
    """Whether step hooks are registered on this optimizer or on all optimizers (torch
    runs them in ``step``; the direct call would skip them)."""
    from torch.optim import optimizer as torch_optimizer

    return bool(
        optimizer._optimizer_step_pre_hooks
        or optimizer._optimizer_step_post_hooks
        or torch_optimizer._global_optimizer_pre_hooks
        or torch_optimizer._global_optimizer_post_hooks
    )


@torch.no_grad()
def adam_step(optimizer: torch.optim.Optimizer) -> None:
    """``optimizer.step()``: for a fused CPU Adam past its first step, the fused kernel
    called directly on the optimizer's state (what torch's fused path runs, Python
    bookkeeping aside); otherwise ``optimizer.step()`` itself."""
    groups = _direct_groups(optimizer)
    if groups is None:
        optimizer.step()
        return
    for group, params, states in groups:
        if not params:
            continue
        steps = [s["step"] for s in states]
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params,
            [p.grad for p in params],
            [s["exp_avg"] for s in states],
            [s["exp_avg_sq"] for s in states],
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
