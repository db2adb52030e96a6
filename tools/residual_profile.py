"""The straightening residual of v_ode and of v_sde over t, from run checkpoints.

    python -m tools.residual_profile RUN [RUN ...] [--states 1024] [--seed 0]

For replay states of each run's checkpoint (its buffer) and fresh u0, the straightening
target u_tg is the noise-free rollout of the whole sampler (as in training); the table
gives Eq. lfm's residual ``|| v(s, x_t, t) - (u_tg - u0) ||^2`` of each field at the
prefix's step times and at t = (K-L)/K, and how far the prefix's own end state u_cut lies
from the straight line's point x_{(K-L)/K} (0 for a perfectly straight prefix). With a
shared network both fields are the same and the columns agree. It answers where in t a
separate v_ode stops fitting its target (docs/results/decoupled-prefix.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from envs import UsageError
from model_format import transport_plan
from training.agent import build_sampler
from training.diagnostics import field_residual
from training.export import build_networks, load_run
from training.flow import integrate
from training.numerics import flush_subnormals


def profile(run: Path, states: int, seed: int) -> list[str]:
    """Markdown rows of one run: one per time, then the prefix end's distance to the line."""
    config, state = load_run(run, allow_unfinished=True)
    fields, _ = build_networks(config, state)
    sampler = build_sampler(config)
    if state.buffer["size"] == 0:
        raise UsageError(f"{run}: the checkpoint's replay buffer is empty")
    generator = torch.Generator().manual_seed(seed)
    obs = state.buffer["obs"][torch.randint(0, state.buffer["size"], (states,), generator=generator)]
    u0 = torch.randn(states, len(state.action_low), generator=generator)
    plan = transport_plan(sampler.steps, sampler, stochastic=False)
    prefix = [s for s in plan if s.prefix]
    with torch.no_grad():
        u_cut = integrate(fields, obs, u0, prefix)
        u_target = integrate(fields, obs, u_cut, [s for s in plan if not s.prefix])
        end = sampler.prefix_end
        times = sorted({s.t0 for s in prefix} | {end})
        kind = "separate" if fields.separate else "shared"
        rows = [
            f"| {run.name} | {kind} | {t:.3f} | {field_residual(fields.ode, obs, u0, u_target, t):.3f} | "
            f"{field_residual(fields.sde, obs, u0, u_target, t):.3f} |"
            for t in times
        ]
        gap = float((u_cut - (end * u_target + (1 - end) * u0)).pow(2).sum(-1).mean())
    return rows + [f"| {run.name} | {kind} | u_cut off the line (squared L2 to x_(K-L)/K) | {gap:.3f} | |"]


def main(argv: list[str] | None = None) -> int:
    """Print the table for every run given."""
    parser = argparse.ArgumentParser(prog="python -m tools.residual_profile", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (training.train --out)")
    parser.add_argument("--states", type=int, default=1024, help="replay states per run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the states and u0 drawn")
    args = parser.parse_args(argv)
    flush_subnormals()
    if args.states < 1:
        print(f"error: --states must be at least 1, got {args.states}", file=sys.stderr)
        return 2
    lines = ["| run | prefix network | t | v_ode residual | v_sde residual |", "|---|---|---|---|---|"]
    try:
        for run in args.runs:
            lines += profile(run, args.states, args.seed)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
