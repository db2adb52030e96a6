"""The entropy-accounting experiment's decision, computed from its run folders.

    python -m tools.entropy_decision docs/runs/dp/*-s[0-9] docs/runs/entropy/*-s[0-9] [--seeds 0 1 2]
        [--tasks Hopper-v5 HalfCheetah-v5]

Arms: the accounting (``surrogate``: the paper's log N(u0) plus the tail transitions;
``tail``: the tail term alone, ``--no-surrogate-u0``) x the prefix network (``shared``,
``separate``), on the MuJoCo tasks of ``--tasks`` (final evaluation at ``--steps``; a
task or arm without runs counts as missing, a run of another task is refused) and on
MultiGoal-v0 (final evaluation at ``--multigoal-steps``, goal visits from its metrics).
SB3 SAC runs (``training.baselines``) of the same seeds are the goal's reference. Every
arm must have run at one precision. The rule, fixed before any trial of the grid ran:

- A challenger replaces the incumbent when, on the one-step protocol, its score (the mean
  over tasks of its mean return divided by the two arms' mean on that task) is at least
  ``GAIN`` times the incumbent's, and on no task is its mean below the incumbent's by
  more than the seeds' pooled std, ``sqrt((std_a^2 + std_b^2) / 2)``. If the one-step
  scores are within ``GAIN`` of each other (a tie), the standard protocol decides by the
  same test; otherwise the incumbent stays.
- MultiGoal-v0 vetoes a change whose arm reaches fewer distinct goals (goals with at least
  one visit in 20 episodes, averaged over seeds and both protocols).
- First the accounting with the shared prefix (incumbent: ``surrogate``), then the prefix
  kind with the chosen accounting (incumbent: ``shared``).

Then checks the goal for the chosen default: one-step >= 95% of standard and >= SAC's
mean on every MuJoCo task, and every MultiGoal-v0 goal reached in at least 3 of 20
episodes under both protocols. Prints markdown. The accounting is decided once both
shared-prefix arms have their final evaluation on every task and seed (MultiGoal-v0
included): that comparison reads nothing else. The prefix kind and the goal wait for the
whole grid. Exits 1 until both are decided (the missing trials listed), 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from tools.prefix_decision import ONE_STEP_SHARE, final_returns, sac_check, sac_returns
from training.run.config import CONFIG_FILE, read_config_json
from training.run.metrics import METRICS_FILE, read_metrics

ACCOUNTINGS = ("surrogate", "tail")
PREFIXES = ("shared", "separate")
PROTOCOLS = ("standard", "one_step")
GAIN = 1.05  # the challenger's score must be 5% above the incumbent's
MULTIGOAL = "MultiGoal-v0"
GOALS = ("0", "1", "2", "3")
GOAL_VISITS = 3  # the goal: each goal in at least 3 of 20 episodes
TASKS = ["Hopper-v5", "HalfCheetah-v5"]  # the MuJoCo tasks whose returns decide


def arm_of(config: dict) -> tuple[str, str]:
    """(accounting, prefix) of a TRFP run's config (fields absent in older configs are defaults)."""
    accounting = "surrogate" if config.get("surrogate_u0", True) else "tail"
    return accounting, config.get("prefix_network", "shared")


def goal_visits(folder: Path, step: int) -> dict[str, dict[str, int]] | None:
    """{protocol: {goal: visits}} of a MultiGoal-v0 run's evaluation at ``step``."""
    for row in read_metrics(folder):
        if int(row["step"]) == step:
            try:
                return {p: {g: int(float(row[f"eval/{p}_goals_{g}"])) for g in GOALS} for p in PROTOCOLS}
            except (KeyError, ValueError):
                raise ValueError(f"{folder} logs no goal visits (eval/*_goals_*) at step {step}") from None
    return None


def collect(
    runs: list[Path], seeds: list[int], step: int, multigoal_step: int, tasks: list[str] = TASKS
) -> tuple[dict, dict, list[tuple]]:
    """The grid {task: {arm or "sac": {seed: result}}}, each arm's precisions, what is missing
    (every trial of ``tasks`` and MultiGoal-v0: a task with no run given is missing, not
    left out of the decision)."""
    grid: dict = defaultdict(lambda: defaultdict(dict))
    precisions: dict = defaultdict(set)
    seen: dict = {}  # (env, arm, seed) -> the run's config and metrics, as bytes
    for run in runs:
        folder = run.parent if run.name == METRICS_FILE else run
        if not (folder / CONFIG_FILE).exists():
            raise ValueError(f"{folder} is not a run folder (no {CONFIG_FILE})")
        if not (folder / METRICS_FILE).exists():
            continue  # a trial started before its first evaluation: its result is missing
        config = read_config_json(folder)
        env, seed = config["env"], int(config["seed"])
        if env not in tasks and env != MULTIGOAL:
            raise ValueError(f"{folder} is a run of {env}, not of a task that decides ({', '.join(tasks)}; --tasks)")
        if seed not in seeds:
            continue
        if "algorithm" in config:  # an SB3 SAC baseline
            returns = final_returns(folder, step)
            if returns is not None:
                grid[env]["sac"][seed] = returns
            continue
        arm = arm_of(config)
        # A finished trial's copy (docs/runs/entropy beside its sweep folder) is the same run:
        # counted once. Another run of the same arm and seed is an error.
        content = ((folder / CONFIG_FILE).read_bytes(), (folder / METRICS_FILE).read_bytes())
        if (env, arm, seed) in seen:
            if seen[env, arm, seed] == content:
                continue
            raise ValueError(f"{folder}: a second run of {env} {'/'.join(arm)} seed {seed} among the runs given")
        seen[env, arm, seed] = content
        precisions[arm].add(config.get("precision", "fp32"))  # configs before the field ran fp32
        if env == MULTIGOAL:
            returns, visits = final_returns(folder, multigoal_step), goal_visits(folder, multigoal_step)
            if returns is not None:
                grid[env][arm][seed] = returns | {"goals": visits}
        else:
            returns = final_returns(folder, step)
            if returns is not None:
                grid[env][arm][seed] = returns
    arms = [(a, p) for a in ACCOUNTINGS for p in PREFIXES]
    for task in (*tasks, MULTIGOAL):  # MultiGoal-v0 for the veto
        grid[task]  # noqa: B018 - touched: a task without runs has every trial missing
    missing = [
        (task, arm, seed) for task in sorted(grid) for arm in arms for seed in seeds if seed not in grid[task][arm]
    ]
    return grid, precisions, missing


def missing_lines(missing: list[tuple]) -> list[str]:
    """One markdown item per missing trial."""
    return [f"- {task} {'/'.join(arm)} seed {seed}" for task, arm, seed in missing]


def mujoco_tasks(grid: dict) -> list[str]:
    """The tasks whose returns decide (all but MultiGoal-v0)."""
    return sorted(t for t in grid if t != MULTIGOAL)


def protocol_stats(grid: dict, task: str, arm: tuple[str, str], protocol: str) -> tuple[float, float]:
    """Mean and std over seeds of an arm's final return."""
    values = np.array([r[protocol] for r in grid[task][arm].values()])
    return float(values.mean()), float(values.std())


def compare(grid: dict, challenger: tuple, incumbent: tuple, protocol: str) -> tuple[float, list[str]]:
    """The score ratio (challenger / incumbent) and the tasks where the challenger is
    below the incumbent by more than the pooled std of the seeds."""
    score = {challenger: 0.0, incumbent: 0.0}
    worse = []
    tasks = mujoco_tasks(grid)
    for task in tasks:
        (mean_c, std_c), (mean_i, std_i) = (
            protocol_stats(grid, task, arm, protocol) for arm in (challenger, incumbent)
        )
        scale = (mean_c + mean_i) / 2
        if scale <= 0:
            raise ValueError(f"{task}: the {protocol} returns average {scale:.1f}; the score needs positive returns")
        score[challenger] += mean_c / scale / len(tasks)
        score[incumbent] += mean_i / scale / len(tasks)
        if mean_c < mean_i - np.sqrt((std_c**2 + std_i**2) / 2):
            worse.append(task)
    return score[challenger] / score[incumbent], worse


def distinct_goals(grid: dict, arm: tuple) -> float | None:
    """Goals with at least one visit, averaged over seeds and protocols (None without MultiGoal)."""
    runs = grid.get(MULTIGOAL, {}).get(arm, {})
    counts = [sum(v > 0 for v in r["goals"][p].values()) for r in runs.values() for p in PROTOCOLS]
    return float(np.mean(counts)) if counts else None


def decide(grid: dict, challenger: tuple, incumbent: tuple) -> tuple[tuple, str]:
    """The rule of the module doc for one pair: the arm chosen and why."""
    label = lambda arm: "/".join(arm)  # noqa: E731
    ratio, worse = compare(grid, challenger, incumbent, "one_step")
    why = f"one-step score ratio {ratio:.3f}"
    if 1 / GAIN < ratio < GAIN:
        ratio, worse = compare(grid, challenger, incumbent, "standard")
        why += f" is a tie; standard score ratio {ratio:.3f}"
    if ratio < GAIN:
        return incumbent, f"{why} < {GAIN}: `{label(incumbent)}` stays"
    if worse:
        return incumbent, f"{why}, but lower beyond the seeds' std on {', '.join(worse)}: `{label(incumbent)}` stays"
    goals_c, goals_i = distinct_goals(grid, challenger), distinct_goals(grid, incumbent)
    if goals_c is not None and goals_i is not None and goals_c < goals_i:
        return incumbent, f"{why}, but MultiGoal-v0 vetoes: {goals_c:.2f} distinct goals against {goals_i:.2f}"
    return challenger, f"{why} >= {GAIN}, lower on no task beyond the seeds' std: `{label(challenger)}`"


def table(grid: dict, seeds: list[int], arms: list[tuple] | None = None) -> list[str]:
    """Every arm (or those of ``arms``) on every task: mean +- std over seeds and each seed."""
    lines = [
        "| task | accounting | prefix | standard | one-step | one-step / standard | per seed (standard / one-step) "
        "| distinct goals |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task in sorted(grid):
        for arm in arms or [(a, p) for a in ACCOUNTINGS for p in PREFIXES]:
            (std_mean, std_std), (one_mean, one_std) = (protocol_stats(grid, task, arm, p) for p in PROTOCOLS)
            runs = [grid[task][arm][s] for s in seeds]
            per_seed = ", ".join(f"{r['standard']:.1f} / {r['one_step']:.1f}" for r in runs)
            goals = distinct_goals(grid, arm) if task == MULTIGOAL else None
            lines.append(
                f"| {task} | {arm[0]} | {arm[1]} | {std_mean:.1f} +- {std_std:.1f} | {one_mean:.1f} +- {one_std:.1f} "
                f"| {one_mean / std_mean:.2f} | {per_seed} | {'-' if goals is None else f'{goals:.2f}'} |"
            )
        sac = sac_returns(grid, task, seeds)
        if sac:
            lines.append(
                f"| {task} | SB3 SAC, mean action | - | {np.mean(sac):.1f} +- {np.std(sac):.1f} | - | - "
                f"| {', '.join(f'{v:.1f}' for v in sac)} | - |"
            )
    return lines


def goal_check(grid: dict, arm: tuple, seeds: list[int]) -> list[str]:
    """The goal for the chosen default, task by task."""
    lines = []
    for task in mujoco_tasks(grid):
        (std_mean, _), (one_mean, _) = (protocol_stats(grid, task, arm, p) for p in PROTOCOLS)
        share = one_mean / std_mean
        line = f"- {task}: one-step {one_mean:.1f} is {100 * share:.0f}% of standard "
        line += f"({'met' if share >= ONE_STEP_SHARE else 'NOT met'})"
        lines.append(line + sac_check(grid, task, seeds, one_mean))
    if MULTIGOAL in grid:
        for seed in seeds:
            goals = grid[MULTIGOAL][arm][seed]["goals"]
            met = all(v >= GOAL_VISITS for p in PROTOCOLS for v in goals[p].values())
            visits = "; ".join(f"{p} " + "/".join(str(goals[p][g]) for g in GOALS) for p in PROTOCOLS)
            lines.append(f"- MultiGoal-v0 seed {seed}: goals 0/1/2/3 {visits} ({'met' if met else 'NOT met'})")
    return lines


def report(grid: dict, seeds: list[int], step: int, multigoal_step: int, precision: str) -> str:
    """The markdown table, both decisions and the goal check."""
    accounting_arm, why_accounting = decide(grid, ("tail", "shared"), ("surrogate", "shared"))
    accounting = accounting_arm[0]
    prefix_arm, why_prefix = decide(grid, (accounting, "separate"), (accounting, "shared"))
    lines = [
        f"Final evaluation at {step:,} env steps ({MULTIGOAL}: {multigoal_step:,}), seeds "
        f"{', '.join(map(str, seeds))}, {precision}; mean +- std over seeds, then every seed:",
        "",
        *table(grid, seeds),
        "",
        f"**Accounting: `{accounting}`** ({why_accounting}).",
        f"**Prefix network: `{prefix_arm[1]}`** ({why_prefix}).",
        "",
        f"Goal for `{accounting}` / `{prefix_arm[1]}`:",
        *goal_check(grid, prefix_arm, seeds),
    ]
    return "\n".join(lines)


def accounting_report(
    grid: dict, seeds: list[int], step: int, multigoal_step: int, precision: str, missing: list[tuple]
) -> str:
    """The accounting's decision alone (both shared-prefix arms complete), and the trials
    that the prefix decision still waits for."""
    shared = [(a, "shared") for a in ACCOUNTINGS]
    arm, why = decide(grid, ("tail", "shared"), ("surrogate", "shared"))
    lines = [
        f"Final evaluation at {step:,} env steps ({MULTIGOAL}: {multigoal_step:,}), seeds "
        f"{', '.join(map(str, seeds))}, {precision}, the shared-prefix arms; mean +- std over seeds, then every seed:",
        "",
        *table(grid, seeds, shared),
        "",
        f"**Accounting: `{arm[0]}`** ({why}).",
        f"**Prefix network: not decided**: {len(missing)} trial(s) missing or short of their final evaluation:",
        *missing_lines(missing),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog="python -m tools.entropy_decision", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of the experiment (TRFP and SAC)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=TASKS, help="the MuJoCo tasks whose returns decide")
    parser.add_argument("--steps", type=int, default=100_000, help="the evaluation that counts (MuJoCo tasks)")
    parser.add_argument("--multigoal-steps", type=int, default=20_000, help="the evaluation that counts (MultiGoal)")
    args = parser.parse_args(argv)
    try:
        grid, precisions, missing = collect(args.runs, args.seeds, args.steps, args.multigoal_steps, args.tasks)
        used = set().union(*precisions.values())
        if MULTIGOAL in args.tasks:
            raise ValueError(f"--tasks: {MULTIGOAL} vetoes a change, it does not decide one; name the MuJoCo tasks")
        if len(used) > 1:
            raise ValueError(f"the arms ran at different precisions ({', '.join(sorted(used))}); runs must match")
        if any(arm[1] == "shared" for _task, arm, _seed in missing):
            print(f"not decided: {len(missing)} trial(s) missing or short of their final evaluation:")
            print("\n".join(missing_lines(missing)))
            return 1
        if missing:
            print(accounting_report(grid, args.seeds, args.steps, args.multigoal_steps, used.pop(), missing))
            return 1
        text = report(grid, args.seeds, args.steps, args.multigoal_steps, used.pop())
    except (ValueError, KeyError, json.JSONDecodeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
