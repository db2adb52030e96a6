"""The evaluation vocabulary shared by the trainer, its evaluation tools and the baselines."""

from __future__ import annotations

# Evaluation protocols of the paper (Sec. 4.5): tail dropped, Q-guided selection;
# "standard" runs the training K, "one_step" a single Euler step.
PROTOCOLS = ("standard", "one_step")
# Evaluation episodes use env seeds seed + EVAL_SEED_OFFSET + i, never a training seed.
EVAL_SEED_OFFSET = 100_000


def protocol_steps(flow_steps: int, protocol: str) -> int:
    """K of an evaluation protocol: the training K (standard) or 1 (one-step)."""
    return flow_steps if protocol == "standard" else 1
