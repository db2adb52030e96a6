"""How noisy the logged entropy diagnostics are: many draws of them from one checkpoint.

    python -m tools.log_density_spread RUN [RUN ...] [--draws 40] [--seed 0]

Each evaluation logs one draw of ``diag/surrogate_log_prob`` and ``diag/mc_log_prob``
(``training.algo.diagnostics``: MC_STATES replay states, MC_SAMPLES actions each, a mixture of
MC_COMPONENTS components). This repeats that draw ``--draws`` times on a run's checkpoint,
with fresh states and noise each time, and prints the spread between draws beside the
per-action Monte Carlo log-densities pooled over all draws: a left tail far below the
median means a single action can pull one logged estimate down (the finite mixture
misses where the true density still has mass), so one outlying evaluation need not mean
the policy changed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from envs import UsageError
from training.algo.agent import TRFPAgent
from training.algo.diagnostics import MC_STATES, action_log_density_samples
from training.algo.numerics import flush_subnormals
from training.export import load_run
from training.run.replay import buffer_observations

HEADER = (
    "| run | step | draws | surrogate log p, mean +- std (min, max) | MC log p, mean +- std (min, max) "
    "| per-action MC log p: median, 0.1% quantile, min | largest (median - mean) of one draw |\n"
    "|---|---|---|---|---|---|---|"
)


def spread(run: Path, draws: int, seed: int) -> str:
    """One markdown row: the spread of ``draws`` draws of the two diagnostics on ``run``."""
    config, state = load_run(run, allow_unfinished=True)
    observations = torch.from_numpy(buffer_observations(run, config.env, config.buffer_size))
    size = len(observations)
    if size == 0:
        raise UsageError(f"{run}: the checkpoint's replay buffer is empty")
    low, high = np.asarray(state.action_low, np.float32), np.asarray(state.action_high, np.float32)
    agent = TRFPAgent(config, state.obs_dim, low, high, torch.device("cpu"))
    agent.load_state_dict(state.agent)
    torch.manual_seed(seed)
    surrogates, estimates, pulls, pooled = [], [], [], []
    for _ in range(draws):
        obs = observations[torch.randint(0, size, (MC_STATES,))]
        samples = action_log_density_samples(agent, obs)
        if samples is None:
            raise UsageError(f"{run}: the sampler's last tail transition is noise-free; there is no density")
        surrogate, mc = samples
        surrogates.append(float(surrogate.mean()))
        estimates.append(float(mc.mean()))
        pulls.append(float(mc.median() - mc.mean()))
        pooled.append(mc)
    actions = torch.cat(pooled)

    def summary(values: list[float]) -> str:
        return f"{np.mean(values):.2f} +- {np.std(values):.2f} ({min(values):.2f}, {max(values):.2f})"

    tail = f"{actions.median():.2f}, {torch.quantile(actions, 0.001):.2f}, {actions.min():.2f}"
    cells = [
        run.name,
        f"{state.step:,}",
        str(draws),
        summary(surrogates),
        summary(estimates),
        tail,
        f"{max(pulls):.2f}",
    ]
    return "| " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    """Print one row per run given."""
    parser = argparse.ArgumentParser(prog="python -m tools.log_density_spread", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (with a checkpoint)")
    parser.add_argument("--draws", type=int, default=40, help="draws of the diagnostics per run (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the states and noise (default 0)")
    args = parser.parse_args(argv)
    if not 2 <= args.draws <= 10_000:
        parser.error(f"--draws must be from 2 (a spread) to 10000, got {args.draws}")
    flush_subnormals()
    torch.set_num_threads(1)
    try:
        rows = [spread(run, args.draws, args.seed) for run in args.runs]
    except (UsageError, ValueError) as exc:  # CheckpointError and MetricsError are ValueErrors
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join([HEADER, *rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
