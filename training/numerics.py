"""Process-wide floating-point settings for long torch runs.

Trained critics have pre-activations far below zero (down to about -217 on the shipped
Walker2d-v5 critic), where Mish's exp, softplus and sigmoid underflow into subnormal
floats; x86 cores handle those through a slow microcode path, and one update took ~45 ms
instead of ~22 ms. Flushing subnormals to zero (FTZ/DAZ) removes the slow path; values
that small are zero for every purpose of the networks.
"""

from __future__ import annotations

import torch


def flush_subnormals(enabled: bool = True) -> bool:
    """Set FTZ/DAZ on this thread; returns whether the CPU supports it.

    Call it before the first parallel torch op: torch's intra-op worker threads copy the
    floating-point mode of the thread that starts them, and set later it does not reach
    threads already running (measured: no effect).
    """
    return bool(torch.set_flush_denormal(enabled))
