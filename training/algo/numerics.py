"""Process-wide floating-point settings for long torch runs.

Trained critics have pre-activations far below zero (down to about -217 on the shipped
Walker2d-v5 critic), where Mish's exp, softplus and sigmoid underflow into subnormal
floats; x86 cores handle those through a slow microcode path, and one update took ~45 ms
instead of ~22 ms. Flushing subnormals to zero (FTZ/DAZ) removes the slow path; values
that small are zero for every purpose of the networks.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


def flush_subnormals(enabled: bool = True) -> bool:
    """Set FTZ/DAZ on this thread; returns whether the CPU supports it.

    Call it before the first parallel torch op: torch's intra-op worker threads copy the
    floating-point mode of the thread that starts them, and set later it does not reach
    threads already running (measured: no effect).
    """
    return bool(torch.set_flush_denormal(enabled))


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Torch ops on this thread alone inside the block, the thread count restored after.

    For batch-1 work (acting while training, one evaluation state): splitting a tiny
    matmul over threads costs a wake-up and a barrier per op. Measured with Hopper-v5's
    stochastic sampler at batch 1 on 2 threads: 5.3 ms per action against 0.9 ms on one,
    and 22 ms when other processes hold the cores (tools.train_bench, docs/benchmarks.md).
    """
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
