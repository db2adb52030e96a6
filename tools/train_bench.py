"""Training throughput: TRFP against Stable-Baselines3 SAC, side by side in one run.

    python -m tools.train_bench [--env Hopper-v5] [--json]

Times, at the paper's sizes (3x256 Mish, batch 256, one update per env step), the TRFP
update alone and whole training steps (env step + acting + update), in fp32 and with
``--precision bf16``, then the same for Stable-Baselines3 SAC with the same network
sizes, batch and update ratio; the goals are fp32 >= 1.2x and bf16 >= 2.0x SAC's env
steps/s. Prints
updates/s, env steps/s, the ratio, the FLOP count of one TRFP update and the achieved
GFLOP/s.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from envs import make_env
from model_format import ACTOR_FILE, CRITIC_FILE, load_card
from training.algo.agent import TRFPAgent, build_actors
from training.algo.buffer import ReplayBuffer
from training.algo.flow import gradient_cut
from training.algo.numerics import flush_subnormals
from training.algo.onnx_graphs import load_onnx_weights
from training.algo.precision import cpu_bf16_matmul
from training.run.config import TrainConfig


def mlp_macs(sizes: list[int]) -> int:
    """Multiply-accumulates of one row through an MLP with these layer sizes."""
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def trfp_update_flops(config: TrainConfig, obs_dim: int, act_dim: int) -> float:
    """Matmul FLOPs of one TRFP update (a backward pass counted as twice the forward).

    Prefix (no graph) on s and s' together, the target tail and target critics on s',
    critic forward + backward, actor tail forward + backward through critics used as
    constants (input gradient only), and the straightening forward + backward.
    """
    b = config.batch_size
    v_sde, _ = build_actors(config, obs_dim, act_dim)
    actor = 2 * sum(layer.in_features * layer.out_features for layer in v_sde.linear_layers())  # FLOPs per row
    critic = 2 * 2 * mlp_macs([obs_dim + act_dim, *config.critic_sizes, 1])  # twin
    cut = gradient_cut(config.flow_steps, config.tail_steps)
    prefix_evals = sum(2 if config.solver == "heun" else 1 for _ in range(cut))
    tail_evals = config.flow_steps - cut
    flops = prefix_evals * 2 * b * actor  # prefix of s and s'
    flops += tail_evals * b * actor + b * critic  # critic target
    flops += 3 * b * critic  # critic loss, forward + backward
    flops += 3 * tail_evals * b * actor + 2 * b * critic  # truncated actor loss
    if config.straightening and config.fm_weight > 0:
        flops += 3 * b * actor
    return float(flops)


def fill(buffer: ReplayBuffer, env, n: int, seed: int) -> np.ndarray:
    """``n`` random transitions into ``buffer``; returns the last observation."""
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated)
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    return obs


class _TrfpCase:
    """A TRFP agent on its own env and filled buffer, stepped in chunks.

    ``weights``: a model folder whose trained actor and critics the networks start from
    (trained values are where subnormal floats appear; fresh networks have none).
    ``precision``: the update's compute (``--precision`` of the trainer).
    """

    def __init__(self, env_id: str, precision: str, warmup: int, weights: Path | None = None):
        self.env = make_env(env_id, seed=0)
        obs_dim, act_dim = self.env.observation_space.shape[0], self.env.action_space.shape[0]
        self.buffer = ReplayBuffer(100_000, obs_dim, act_dim, torch.device("cpu"))
        self.obs = fill(self.buffer, self.env, 2_000, seed=0)
        torch.manual_seed(0)
        self.config = TrainConfig(env=env_id, precision=precision)
        space = self.env.action_space
        self.agent = TRFPAgent(self.config, obs_dim, space.low, space.high, torch.device("cpu"))
        if weights is not None:
            load_onnx_weights(weights / ACTOR_FILE, weights / CRITIC_FILE, self.agent.actor, self.agent.critic)
            self.agent.critic_target.load_state_dict(self.agent.critic.state_dict())
            self.agent.refresh_compute()
        self.updates(warmup)

    def updates(self, n: int) -> None:
        for _ in range(n):
            self.agent.update(self.buffer.sample(256))

    def steps(self, n: int) -> None:
        for _ in range(n):
            action = self.agent.explore(self.obs)
            next_obs, reward, terminated, truncated, _ = self.env.step(action)
            self.buffer.add(self.obs, action, reward, next_obs, terminated)
            self.obs = next_obs if not (terminated or truncated) else self.env.reset()[0]
            self.agent.update(self.buffer.sample(256))


class _SacCase:
    """Stable-Baselines3 SAC with TRFP's sizes, stepped in chunks."""

    def __init__(self, env_id: str, warmup: int):
        from stable_baselines3 import SAC

        hidden = [256, 256, 256]
        self.model = SAC(
            "MlpPolicy",
            make_env(env_id, seed=0),
            batch_size=256,
            learning_starts=2_000,
            train_freq=1,
            gradient_steps=1,
            policy_kwargs={"net_arch": {"pi": hidden, "qf": hidden}, "activation_fn": torch.nn.Mish},
            seed=0,
            device="cpu",
            verbose=0,
        )
        self.model.learn(total_timesteps=2_000 + warmup)

    def updates(self, n: int) -> None:
        self.model.train(gradient_steps=n, batch_size=256)

    def steps(self, n: int) -> None:
        self.model.learn(total_timesteps=n, reset_num_timesteps=False)


def interleaved(env_id: str, updates: int, steps: int, warmup: int, chunks: int = 10) -> dict[str, dict[str, float]]:
    """Updates/s and env steps/s of TRFP fp32, TRFP bf16 and SB3 SAC measured in
    alternating chunks, the median chunk of each: on a shared machine whose speed drifts
    by 30% within a minute, back-to-back runs compare the drift, not the algorithms."""
    cases = {"fp32": _TrfpCase(env_id, "fp32", warmup), "bf16": _TrfpCase(env_id, "bf16", warmup)}
    cases["sac"] = _SacCase(env_id, warmup)
    out: dict[str, dict[str, float]] = {name: {} for name in cases}
    for kind, total in (("updates", updates), ("steps", steps)):
        per_chunk = max(1, total // chunks)
        seconds: dict[str, list[float]] = {name: [] for name in cases}
        for _ in range(chunks):
            for name, case in cases.items():
                started = time.perf_counter()
                getattr(case, kind)(per_chunk)
                seconds[name].append((time.perf_counter() - started) / per_chunk)
        key = "updates_per_s" if kind == "updates" else "env_steps_per_s"
        for name, times in seconds.items():
            out[name][key] = 1.0 / float(np.median(times))
    return out


def seconds_per(run, n: int) -> float:
    """Seconds per unit of ``run(n)``, timed once."""
    started = time.perf_counter()
    run(n)
    return (time.perf_counter() - started) / n


def bench_trfp(
    env_id: str, updates: int, steps: int, warmup: int, weights: Path | None = None, precision: str = "fp32"
) -> dict:
    """TRFP updates/s on a filled buffer, then env steps/s of the full training step."""
    case = _TrfpCase(env_id, precision, warmup, weights)
    update_s, step_s = seconds_per(case.updates, updates), seconds_per(case.steps, steps)
    flops = trfp_update_flops(case.config, case.env.observation_space.shape[0], case.env.action_space.shape[0])
    return {
        "updates_per_s": 1.0 / update_s,
        "env_steps_per_s": 1.0 / step_s,
        "update_flops": flops,
        "achieved_gflops": flops / update_s / 1e9,
    }


def bench_sac(env_id: str, updates: int, steps: int, warmup: int) -> dict:
    """The same measurements for Stable-Baselines3 SAC with TRFP's sizes."""
    case = _SacCase(env_id, warmup)
    update_s, step_s = seconds_per(case.updates, updates), seconds_per(case.steps, steps)
    return {"updates_per_s": 1.0 / update_s, "env_steps_per_s": 1.0 / step_s}


def main(argv: list[str] | None = None) -> int:
    """Run both benchmarks and print the comparison."""
    p = argparse.ArgumentParser(prog="python -m tools.train_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--updates", type=int, default=200, help="timed updates of each algorithm")
    p.add_argument("--steps", type=int, default=200, help="timed whole training steps of each algorithm")
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument(
        "--chunks", type=int, default=10, help="alternating chunks of the paired comparison (its median chunk counts)"
    )
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    p.add_argument(
        "--trained-weights",
        type=Path,
        default=None,
        help="model folder to start a second TRFP case from (default: models/ENV if shipped; 'none' to skip)",
    )
    p.add_argument(
        "--no-flush-subnormals",
        action="store_true",
        help="leave subnormal floats on (to measure what the flush saves)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if min(args.updates, args.steps, args.chunks) < 1 or args.warmup < 0:
        p.error("--updates, --steps and --chunks must be 1 or more, --warmup 0 or more")
    flushed = False if args.no_flush_subnormals else flush_subnormals()
    if args.threads:
        torch.set_num_threads(args.threads)
    weights = args.trained_weights
    if weights is None and (Path("models") / args.env).is_dir():
        weights = Path("models") / args.env
    if weights is not None and str(weights) == "none":
        weights = None
    if weights is not None and load_card(weights).env_id != args.env:
        p.error(f"--trained-weights {weights} was trained on another env than {args.env}")
    trfp = bench_trfp(args.env, args.updates, args.steps, args.warmup)
    bf16 = bench_trfp(args.env, args.updates, args.steps, args.warmup, precision="bf16")
    trained = bench_trfp(args.env, args.updates, args.steps, args.warmup, weights) if weights else None
    sac = bench_sac(args.env, args.updates, args.steps, args.warmup)
    paired = interleaved(args.env, args.updates, args.steps, args.warmup, chunks=args.chunks)
    result = {
        "env": args.env,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "subnormals_flushed": flushed,
        "cpu_bf16_matmul": cpu_bf16_matmul(),
        "trfp": trfp,
        "trfp_bf16": bf16,
        "sac": sac,
        "update_ratio": trfp["updates_per_s"] / sac["updates_per_s"],
        "env_step_ratio": trfp["env_steps_per_s"] / sac["env_steps_per_s"],
        "bf16_env_step_ratio": bf16["env_steps_per_s"] / sac["env_steps_per_s"],
        "interleaved": paired,
        "interleaved_env_step_ratio": paired["fp32"]["env_steps_per_s"] / paired["sac"]["env_steps_per_s"],
        "interleaved_bf16_env_step_ratio": paired["bf16"]["env_steps_per_s"] / paired["sac"]["env_steps_per_s"],
    }
    if trained:
        result.update(
            trained_weights=str(weights),
            trfp_trained=trained,
            trained_env_step_ratio=trained["env_steps_per_s"] / sac["env_steps_per_s"],
            trained_over_fresh=trained["updates_per_s"] / trfp["updates_per_s"],
        )
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"{args.env}, 3x256 Mish, batch 256, one update per env step, {result['threads']} torch threads, "
        f"subnormals {'flushed' if flushed else 'NOT flushed'}"
    )
    print(f"{'':24}{'TRFP':>12}{'SB3 SAC':>12}{'ratio':>8}")
    for key, name in (("updates_per_s", "updates/s"), ("env_steps_per_s", "env steps/s")):
        print(f"{name:24}{trfp[key]:12.1f}{sac[key]:12.1f}{trfp[key] / sac[key]:8.2f}")
    hardware = "in hardware" if result["cpu_bf16_matmul"] else "NOT in hardware on this CPU"
    print(f"TRFP --precision bf16 (bf16 matmuls {hardware}):")
    for key, name in (("updates_per_s", "updates/s"), ("env_steps_per_s", "env steps/s")):
        print(f"{name:24}{bf16[key]:12.1f}{sac[key]:12.1f}{bf16[key] / sac[key]:8.2f}")
    print("the same three measured in alternating chunks (median chunk; the comparison that counts here):")
    print(f"{'':24}{'TRFP fp32':>12}{'TRFP bf16':>12}{'SB3 SAC':>12}")
    for key, name in (("updates_per_s", "updates/s"), ("env_steps_per_s", "env steps/s")):
        print(f"{name:24}" + "".join(f"{paired[case][key]:12.1f}" for case in ("fp32", "bf16", "sac")))
    goals = (
        ("fp32", result["interleaved_env_step_ratio"], 1.2),
        ("bf16", result["interleaved_bf16_env_step_ratio"], 2.0),
    )
    for label, ratio, goal in goals:
        print(f"goal: {label} TRFP env steps/s >= {goal}x SAC's: {ratio:.2f}x, {'met' if ratio >= goal else 'NOT met'}")
    print(f"TRFP update: {trfp['update_flops'] / 1e9:.2f} GFLOP, {trfp['achieved_gflops']:.1f} GFLOP/s achieved")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
