"""bf16 compute with fp32 master weights (``--precision bf16``).

Each network keeps its fp32 parameters (the master copies, which Adam updates with fp32
state); a ``Bf16Copy`` is a bf16 twin of it that the update's forward and backward passes
run on. After a backward the twin's gradients go to the masters as fp32; after an
optimizer (or the critic targets' Polyak) step the twin is refreshed from the masters in
one foreach copy. This is not autocast: no per-op casts, the weights are cast once per
step. A network casts its input to bf16 where it starts and its output to fp32 where it
ends (Mish in between runs through the compiled kernel of ``training.algo.kernels``), so the
time features, the flow states, the log-densities, the Bellman target, the losses and
alpha stay fp32.

bf16 pays only where the CPU multiplies bf16 in hardware (AMX or AVX512-BF16: matmuls
~4x the fp32 rate on 512x256 layers here); elsewhere ``auto``, the default, keeps fp32.
It is the default there because it learned as fp32 does on InvertedPendulum-v5 and on
Hopper-v5 (2 seeds at 100K inside fp32's seed spread) at 1.4-1.5x fp32's env steps/s on
one thread (docs/benchmarks.md). On CUDA ``auto`` keeps fp32: not measured there.
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from torch import nn

CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_bf16_matmul() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX or AVX512-BF16, from /proc/cpuinfo)."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return any(flag in flags for flag in CPU_BF16_FLAGS)


def resolve_precision(requested: str, device: torch.device, resumed: str | None = None) -> str:
    """``fp32`` or ``bf16`` for a run: ``auto`` is the resumed run's own precision
    (``resumed``, from its config.json), else bf16 on CPUs with bf16 matmul hardware and
    fp32 elsewhere (on CUDA too, where bf16 learning was not measured)."""
    if requested != "auto":
        return requested
    if resumed in ("fp32", "bf16"):
        return resumed  # a run keeps its precision unless asked otherwise
    if device.type == "cuda":
        return "fp32"
    return "bf16" if cpu_bf16_matmul() else "fp32"


class Bf16Copy:
    """A bf16 twin of a module (its parameters in bf16, its buffers as they are), called
    like the module; the module's own fp32 parameters are the masters.

    The networks cast their input to their weights' dtype where they start and their
    output to fp32 (``FlowActor``, ``TwinCritic``): fp32 in, fp32 out. A twin, not
    ``torch.func.functional_call`` on the masters: swapping parameters per call cost
    more than the bf16 matmuls saved.
    """

    def __init__(self, module: nn.Module):
        self.module = module
        self.twin = copy.deepcopy(module).requires_grad_(False)
        for param in self.twin.parameters():
            param.data = param.data.to(torch.bfloat16)
        self.twin.requires_grad_(any(p.requires_grad for p in module.parameters()))
        self.masters = list(module.parameters())
        self.working = list(self.twin.parameters())

    def __call__(self, *args, **kwargs):
        """The forward of the bf16 twin."""
        return self.twin(*args, **kwargs)

    def grads_to_masters(self) -> None:
        """Move the working copies' gradients to the masters (as fp32), in one foreach
        copy into the masters' gradient buffers once they exist; a parameter that got no
        gradient leaves its master's at None, so Adam skips it as it would in fp32."""
        targets, grads = [], []
        for master, working in zip(self.masters, self.working):
            if working.grad is None:
                master.grad = None
                continue
            if master.grad is None:
                master.grad = torch.empty_like(master)
            targets.append(master.grad)
            grads.append(working.grad)
            working.grad = None
        if grads:
            torch._foreach_copy_(targets, grads)

    @torch.no_grad()
    def refresh(self) -> None:
        """Copy the masters into the working copies (after an optimizer or Polyak step)."""
        torch._foreach_copy_(self.working, self.masters)

    def __getattr__(self, name: str):
        # Attributes other than the forward (act_dim, sigma_head, ...) are the module's.
        return getattr(self.module, name)
