"""Evaluate a model folder offline (ONNX Runtime, no server) over a grid of K and N.

    python -m training.evaluate models/Hopper-v5 --steps 4 1 --candidates 1 4 --episodes 10

Uses the evaluation seeds of ``training.train`` (seed + 100000 + episode), the tail
dropped as in the paper's evaluation; prints one row per (K, N) with the return's mean
and std, and the NFE per action. ``--json`` prints the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from envs import UsageError, make_env, run_episodes
from model_format import ModelFolderError
from training.config import check_flags
from training.protocols import EVAL_SEED_OFFSET


def evaluate_grid(folder: Path, steps: list[int], candidates: list[int], episodes: int, seed: int) -> list[dict]:
    """Return mean/std per (K, N), each over the same ``episodes`` seeds."""
    from model_format.runtime import OnnxPolicy

    policy = OnnxPolicy(folder)
    env = make_env(policy.card.env_id)
    max_steps = env.spec.max_episode_steps if env.spec else None  # episodes that reach it "survive"
    rows = []
    for k in steps:
        for n in candidates:
            rng = np.random.default_rng(seed)

            def act(obs, k=k, n=n, rng=rng):
                return policy.act(obs[None].astype(np.float32), k, n, True, int(rng.integers(2**31))).actions[0]

            results = run_episodes(env, act, episodes, seed + EVAL_SEED_OFFSET)
            returns = np.array([r.ret for r in results])
            nfe = policy.act(np.zeros((1, policy.card.obs_dim), np.float32), k, n).nfe
            row = {"steps": k, "candidates": n, "nfe": nfe, "mean": float(returns.mean()), "std": float(returns.std())}
            row["full_length"] = float(np.mean([r.length >= max_steps for r in results])) if max_steps else None
            if any(r.goal >= 0 for r in results) or policy.card.env_id == "MultiGoal-v0":
                counts = Counter(r.goal for r in results)  # MultiGoal-v0: visits per goal, -1 = none
                row["goals"] = {str(g): counts.get(g, 0) for g in range(4)} | {"none": counts.get(-1, 0)}
            rows.append(row)
    env.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    """Entry point; a bad folder or env prints one line and exits 2."""
    p = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="a model folder (model.json + ONNX files)")
    p.add_argument("--steps", type=int, nargs="+", default=[4, 1], help="K values to evaluate (tail dropped)")
    p.add_argument("--candidates", type=int, nargs="+", default=[4, 1], help="N values (Q-guided selection)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per (K, N)")
    p.add_argument("--seed", type=int, default=0, help="training seed whose evaluation seeds to use")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = p.parse_args(argv)
    checks = [
        (min(args.steps) >= 1, "--steps must be at least 1"),
        (min(args.candidates) >= 1, "--candidates must be at least 1"),
        (args.episodes >= 1, "--episodes must be at least 1"),
        (args.seed >= 0, "--seed must be 0 or more"),
    ]
    try:
        check_flags(checks, UsageError)
        rows = evaluate_grid(args.model, args.steps, args.candidates, args.episodes, args.seed)
    except (ModelFolderError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{args.model} over {args.episodes} episodes (tail dropped)")
    for r in rows:
        line = f"  K={r['steps']} N={r['candidates']:<3} NFE {r['nfe']:<4} return {r['mean']:.1f} +- {r['std']:.1f}"
        if r["full_length"] is not None:
            line += f", {100 * r['full_length']:.0f}% of episodes reach the time limit"
        if "goals" in r:
            line += ", goals " + " ".join(f"{g}:{c}" for g, c in r["goals"].items())
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
