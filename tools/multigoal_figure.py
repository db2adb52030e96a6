"""Trajectories of TRFP and SAC on MultiGoal-v0 (paper Sec. 5.1), one figure per method.

    python -m tools.multigoal_figure --trfp models/MultiGoal-v0 --sac runs/sac-MultiGoal-v0-s0/sac.zip

Runs 20 evaluation episodes of each policy (same start seeds), overlays them in
``docs/figures/multigoal_<method>.png`` and prints how many episodes reached each goal.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from envs import Episode, make_env, run_episodes
from envs.multigoal import BOUND, GOAL_RADIUS, GOALS
from training.run.eval_protocols import EVAL_SEED_OFFSET


def trfp_policy(model_dir: Path, steps: int, candidates: int, seed: int):
    """The exported TRFP model driven through ONNX Runtime (tail dropped)."""
    from model_format.runtime import OnnxPolicy

    policy = OnnxPolicy(model_dir)
    rng = np.random.default_rng(seed)

    def act(obs: np.ndarray) -> np.ndarray:
        return policy.act(obs[None].astype(np.float32), steps, candidates, True, int(rng.integers(2**31))).actions[0]

    return act


def sac_policy(zip_path: Path):
    """A Stable-Baselines3 SAC model acting with its mean action."""
    from stable_baselines3 import SAC

    model = SAC.load(zip_path, device="cpu")
    return lambda obs: model.predict(obs, deterministic=True)[0]


def draw(episodes: list[Episode], title: str, out: Path) -> None:
    """Overlay the episodes' paths with the goals marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for goal in GOALS:
        ax.add_patch(plt.Circle(goal, GOAL_RADIUS, color="tab:green", alpha=0.3))
    for episode in episodes:
        path = episode.positions
        ax.plot(path[:, 0], path[:, 1], color="tab:blue", alpha=0.6, linewidth=1)
        ax.plot(path[-1, 0], path[-1, 1], "o", color="tab:red", markersize=3)
    ax.set_xlim(-BOUND, BOUND)
    ax.set_ylim(-BOUND, BOUND)
    ax.set_aspect("equal")
    ax.set_title(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def goal_counts(episodes: list[Episode]) -> dict[str, int]:
    """Episodes per goal, named by position."""
    counts = Counter(e.goal for e in episodes)
    names = [f"({x:+.0f}, {y:+.0f})" for x, y in GOALS]
    return {name: counts.get(i, 0) for i, name in enumerate(names)} | {"none": counts.get(-1, 0)}


def main(argv: list[str] | None = None) -> int:
    """Draw both figures and print the goal counts as JSON."""
    p = argparse.ArgumentParser(prog="python -m tools.multigoal_figure", description=__doc__.split("\n\n")[0])
    p.add_argument("--trfp", type=Path, required=True, help="TRFP model folder")
    p.add_argument("--sac", type=Path, default=None, help="SB3 SAC zip")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=4, help="TRFP transport steps")
    p.add_argument("--candidates", type=int, default=4, help="TRFP candidates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=Path("docs/figures"))
    args = p.parse_args(argv)
    env = make_env("MultiGoal-v0")
    methods = {
        "trfp": (
            trfp_policy(args.trfp, args.steps, args.candidates, args.seed),
            f"TRFP (K={args.steps}, N={args.candidates})",
        )
    }
    if args.sac is not None:
        methods["sac"] = (sac_policy(args.sac), "SAC")
    summary = {}
    for name, (policy, title) in methods.items():
        episodes = run_episodes(env, policy, args.episodes, args.seed + EVAL_SEED_OFFSET, keep_observations=True)
        draw(episodes, f"{title}: {args.episodes} episodes", args.out_dir / f"multigoal_{name}.png")
        summary[name] = {
            "goals": goal_counts(episodes),
            "return_mean": float(np.mean([e.ret for e in episodes])),
            "return_std": float(np.std([e.ret for e in episodes])),
        }
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
