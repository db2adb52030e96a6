"""Where one TRFP update spends its time: torch profiler table of 20 updates.

    python -m tools.profile_update [--env Hopper-v5] [--threads 2] [--rows 25] [--precision auto]

After 20 warm-up updates, times 100 updates at the paper's sizes on a filled buffer
(random transitions), then prints torch's profiler table (self CPU time by operator) for
20 more, with the share of matrix multiplies and the GFLOP/s they reach (``--warmup``,
``--updates`` and ``--profiled`` change the counts).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile

from envs import make_env
from tools.train_bench import fill, trfp_update_flops
from training.algo.agent import TRFPAgent
from training.algo.buffer import ReplayBuffer
from training.algo.numerics import flush_subnormals
from training.algo.precision import resolve_precision
from training.run.config import TrainConfig

MATMULS = ("aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm")


def main(argv: list[str] | None = None) -> int:
    """Time updates, then profile them."""
    p = argparse.ArgumentParser(prog="python -m tools.profile_update", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--rows", type=int, default=25, help="rows of the profiler table")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto", help="as the trainer's flag")
    p.add_argument("--warmup", type=int, default=20, help="updates before any timing")
    p.add_argument("--updates", type=int, default=100, help="timed updates")
    p.add_argument("--profiled", type=int, default=20, help="updates under the profiler")
    args = p.parse_args(argv)
    if min(args.updates, args.profiled) < 1 or args.warmup < 0:
        p.error("--updates and --profiled must be 1 or more, --warmup 0 or more")
    flush_subnormals()
    torch.set_num_threads(args.threads)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    config = TrainConfig(env=args.env, precision=precision)
    env = make_env(args.env, seed=0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    torch.manual_seed(0)
    agent = TRFPAgent(config, obs_dim, env.action_space.low, env.action_space.high, torch.device("cpu"))
    buffer = ReplayBuffer(100_000, obs_dim, act_dim, torch.device("cpu"))
    fill(buffer, env, 2_000, seed=0)
    for _ in range(args.warmup):
        agent.update(buffer.sample(config.batch_size))
    started = time.perf_counter()
    for _ in range(args.updates):
        agent.update(buffer.sample(config.batch_size))
    update_ms = (time.perf_counter() - started) / args.updates * 1e3
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.profiled):
            agent.update(buffer.sample(config.batch_size))
    events = prof.key_averages()
    total_us = sum(e.self_cpu_time_total for e in events)
    matmul_us = sum(e.self_cpu_time_total for e in events if e.key in MATMULS)
    print(events.table(sort_by="self_cpu_time_total", row_limit=args.rows))
    flops = trfp_update_flops(config, obs_dim, act_dim)
    print(
        f"{precision}: update {update_ms:.2f} ms ({1e3 / update_ms:.1f}/s); under the profiler, matmuls are "
        f"{100 * matmul_us / total_us:.0f}% of self CPU time, {matmul_us / args.profiled / 1e3:.2f} ms per update, "
        f"{flops / (matmul_us / args.profiled / 1e6) / 1e9:.0f} GFLOP/s on {flops / 1e9:.2f} GFLOP"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
