"""The modes of a MultiGoal-v0 policy at its start state: where its first action points.

    python -m tools.multigoal_modes models/MultiGoal-v0 runs/.../last [--draws 4000] [--steps 4] [--seed 0]

For each model folder, ``--draws`` base noises ``u0`` at the state (0, 0), transported with
``--steps`` deterministic steps (tail dropped) and no selection (N=1), as ``policy.onnx``
does; each action is counted for the goal whose direction it is nearest (largest cosine
with (+1, 0), (-1, 0), (0, +1), (0, -1): goals 0-3 of ``envs.multigoal.GOALS``). A policy
that covers every goal puts mass on all four, whatever Q-guided selection then picks.
Prints a markdown table. Needs no torch: the model folders are driven by ONNX Runtime.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from envs.multigoal import GOALS
from model_format.card import ModelFolderError
from model_format.runtime import OnnxPolicy

START = np.zeros(2, np.float32)  # where the episodes start (up to the env's small start noise)


def mode_counts(model: Path, draws: int, steps: int, seed: int) -> np.ndarray:
    """Draws whose first action is nearest each goal's direction, goals in ``GOALS`` order."""
    policy = OnnxPolicy(model)
    if policy.card.env_id != "MultiGoal-v0":
        raise ValueError(f"{model} is a model of {policy.card.env_id}, not of MultiGoal-v0")
    obs = np.repeat(START[None], draws, axis=0)
    # Row i draws its u0 from seed + i (the service's seed rule): draws independent noises.
    actions = policy.act(obs, steps, 1, True, seed).actions
    directions = GOALS / np.linalg.norm(GOALS, axis=1, keepdims=True)
    nearest = np.argmax(actions @ directions.T, axis=1)
    return np.bincount(nearest, minlength=len(GOALS))


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    p = argparse.ArgumentParser(prog="python -m tools.multigoal_modes", description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", type=Path, help="MultiGoal-v0 model folders (model.json + ONNX)")
    p.add_argument("--draws", type=int, default=4000, help="base noises per model")
    p.add_argument("--steps", type=int, default=4, help="K, deterministic transport steps")
    p.add_argument("--seed", type=int, default=0, help="first noise seed (row i uses seed + i)")
    args = p.parse_args(argv)
    if not (1 <= args.draws <= 1_000_000 and 1 <= args.steps <= 1000 and args.seed >= 0):
        print("error: --draws must be from 1 to 1000000, --steps from 1 to 1000, --seed 0 or more", file=sys.stderr)
        return 2
    names = " | ".join(f"goal {g} ({x:+.0f}, {y:+.0f})" for g, (x, y) in enumerate(GOALS))
    lines = [f"| model | {names} | least / most |", "|---|" + "---|" * (len(GOALS) + 1)]
    for model in args.models:
        try:
            counts = mode_counts(model, args.draws, args.steps, args.seed)
        except (OSError, ValueError, ModelFolderError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        shares = counts / counts.sum()
        cells = " | ".join(f"{c} ({100 * s:.0f}%)" for c, s in zip(counts, shares))
        lines.append(f"| {model} | {cells} | {100 * shares.min():.0f}% / {100 * shares.max():.0f}% |")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
