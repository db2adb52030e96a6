"""The decoupled-prefix experiment's decision, computed from its run folders.

    python -m tools.prefix_decision docs/runs/dp/*-s[0-9] [--seeds 0 1 2] [--steps 100000]

Reads each run's ``config.json`` and ``metrics.csv``: TRFP runs of ``shared`` and
``separate`` prefix networks (the entropy ablation, ``--no-surrogate-u0``, and MultiGoal-v0
are left out) and SB3 SAC runs (``training.baselines``) on the same tasks. Applies the
rule fixed in docs/results/decoupled-prefix.md before the last trials finished:

- a variant's score is the sum over tasks of its mean one-step return (the given seeds, at
  the given step) divided by the mean of the two variants' means on that task;
- the higher score wins if the two differ by ``MARGIN`` or more; otherwise the same score
  on the standard protocol decides, again at ``MARGIN``; otherwise ``shared`` stays.

Then checks the issue's goal for the chosen variant on every task: one-step at least 95%
of standard, and at least SAC's mean (where SAC runs of those seeds are given). Prints
markdown; exits 1 while a trial is missing or unfinished (nothing is decided on part of
the grid), 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from training.run.config import CONFIG_FILE, read_config_json
from training.run.metrics import METRICS_FILE, read_metrics

VARIANTS = ("shared", "separate")
MARGIN = 0.1  # about 5% per task with two tasks
FALLBACK = "shared"  # the default before the experiment: no change for existing model folders
ONE_STEP_SHARE = 0.95  # the goal: one-step keeps 95% of the standard protocol's return


def final_returns(folder: Path, step: int) -> dict[str, float] | None:
    """The run's evaluation at ``step``: {"standard": ..., "one_step": ...} for TRFP,
    {"sac": ...} for a baseline; None if the run has not logged that step."""
    for row in read_metrics(folder):
        if int(row["step"]) == step:
            if "eval/return_mean" in row:
                return {"sac": float(row["eval/return_mean"])}
            return {p: float(row[f"eval/{p}_return_mean"]) for p in ("standard", "one_step")}
    return None


def collect(runs: list[Path], seeds: list[int], step: int) -> tuple[dict, list[str]]:
    """{task: {variant or "sac": {seed: returns}}} of the runs that belong to the
    experiment, and what is missing from the grid (task x variant x seed)."""
    grid: dict[str, dict[str, dict[int, dict[str, float]]]] = defaultdict(lambda: defaultdict(dict))
    for run in runs:
        folder = run.parent if run.name == METRICS_FILE else run
        config_path = folder / CONFIG_FILE
        if not config_path.exists() or not (folder / METRICS_FILE).exists():
            raise ValueError(f"{folder} is not a run folder (no {CONFIG_FILE} or {METRICS_FILE})")
        config = read_config_json(folder)
        env, seed = config["env"], int(config["seed"])
        if env == "MultiGoal-v0" or seed not in seeds:
            continue
        if "algorithm" in config:
            variant = "sac"
        elif not config.get("surrogate_u0", True):
            continue  # the entropy ablation: reported beside, not part of the decision
        else:
            variant = config.get("prefix_network", "shared")
        returns = final_returns(folder, step)
        if returns is not None:
            grid[env][variant][seed] = returns
    missing = [
        f"{task} {variant} seed {seed}"
        for task in sorted(grid)
        for variant in VARIANTS
        for seed in seeds
        if seed not in grid[task][variant]
    ]
    return grid, missing


def sac_returns(grid: dict, task: str, seeds: list[int]) -> list[float]:
    """SAC's final returns on ``task``, for the seeds it has."""
    return [grid[task]["sac"][s]["sac"] for s in seeds if s in grid[task]["sac"]]


def sac_check(grid: dict, task: str, seeds: list[int], one_step_mean: float) -> str:
    """The goal's SAC half for ``task``: one-step at least SAC's mean, checked only with
    SAC runs of every seed."""
    sac = sac_returns(grid, task, seeds)
    if len(sac) < len(seeds):
        return f"; SAC: {len(sac)} of {len(seeds)} seeds, not checked"
    return f"; against SAC's mean {np.mean(sac):.1f}: {'met' if one_step_mean >= np.mean(sac) else 'NOT met'}"


def scores(grid: dict, protocol: str) -> dict[str, float]:
    """Each variant's task-normalized score on ``protocol`` (the rule above)."""
    out = dict.fromkeys(VARIANTS, 0.0)
    for task in grid:
        means = {v: np.mean([r[protocol] for r in grid[task][v].values()]) for v in VARIANTS}
        scale = np.mean(list(means.values()))
        for v in VARIANTS:
            out[v] += means[v] / scale
    return out


def decide(grid: dict) -> tuple[str, str]:
    """The chosen variant and why."""
    for protocol in ("one_step", "standard"):
        s = scores(grid, protocol)
        gap = s["separate"] - s["shared"]
        if abs(gap) >= MARGIN:
            winner = "separate" if gap > 0 else "shared"
            return winner, f"{protocol} scores {s['shared']:.3f} (shared) and {s['separate']:.3f} (separate)"
    return FALLBACK, f"both protocols' scores within {MARGIN}: {FALLBACK} stays"


def report(grid: dict, seeds: list[int], step: int) -> str:
    """The markdown tables, the decision and the goal check."""
    lines = [
        f"Final evaluation at {step:,} env steps, seeds {', '.join(map(str, seeds))} "
        "(mean +- std over seeds; per seed):",
        "",
        "| task | variant | standard | one-step | one-step / standard | per seed (standard / one-step) |",
        "|---|---|---|---|---|---|",
    ]
    for task in sorted(grid):
        for variant in VARIANTS:
            runs = [grid[task][variant][s] for s in seeds]
            std_, one = np.array([r["standard"] for r in runs]), np.array([r["one_step"] for r in runs])
            per_seed = ", ".join(f"{a:.1f} / {b:.1f}" for a, b in zip(std_, one))
            lines.append(
                f"| {task} | {variant} | {std_.mean():.1f} +- {std_.std():.1f} | {one.mean():.1f} +- {one.std():.1f} "
                f"| {one.mean() / std_.mean():.2f} | {per_seed} |"
            )
        sac = sac_returns(grid, task, seeds)
        if sac:
            lines.append(
                f"| {task} | SB3 SAC, mean action ({len(sac)} of the seeds) | {np.mean(sac):.1f} +- "
                f"{np.std(sac):.1f} | - | - | {', '.join(f'{v:.1f}' for v in sac)} |"
            )
    one, standard = scores(grid, "one_step"), scores(grid, "standard")
    winner, why = decide(grid)
    lines += [
        "",
        f"Scores (sum over tasks of the variant's mean / the two variants' mean): one-step shared "
        f"{one['shared']:.3f}, separate {one['separate']:.3f}; standard shared {standard['shared']:.3f}, "
        f"separate {standard['separate']:.3f}.",
        f"**Default: `{winner}`** ({why}; margin {MARGIN}).",
        "",
        f"Goal for `{winner}`:",
    ]
    for task in sorted(grid):
        runs = [grid[task][winner][s] for s in seeds]
        one_mean = np.mean([r["one_step"] for r in runs])
        share = one_mean / np.mean([r["standard"] for r in runs])
        kept = "met" if share >= ONE_STEP_SHARE else "NOT met"
        line = f"- {task}: one-step {one_mean:.1f} is {100 * share:.0f}% of standard ({kept})"
        lines.append(line + sac_check(grid, task, seeds, one_mean))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog="python -m tools.prefix_decision", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of the experiment (TRFP and SAC)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=100_000, help="the evaluation that counts")
    args = parser.parse_args(argv)
    try:
        grid, missing = collect(args.runs, args.seeds, args.steps)
    except (ValueError, KeyError, json.JSONDecodeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not grid:
        print("error: no shared or separate TRFP run of these seeds among the runs given", file=sys.stderr)
        return 2
    if missing:
        print(f"not decided: {len(missing)} trial(s) missing or short of {args.steps:,} steps:")
        print("\n".join(f"- {m}" for m in missing))
        return 1
    print(report(grid, args.seeds, args.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
