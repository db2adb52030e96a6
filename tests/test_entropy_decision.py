"""tools.entropy_decision: the fixed rule on made-up logs whose answer is known."""

from __future__ import annotations

import shutil
from pathlib import Path

from tests.conftest import run_module
from tests.test_tools import _fake_run

ARMS = [("surrogate", "shared"), ("surrogate", "separate"), ("tail", "shared"), ("tail", "separate")]
BALANCED = {"standard": (5, 5, 5, 5), "one_step": (5, 5, 5, 5)}
TASKS = ["--tasks", "A-v5", "B-v5"]  # the made-up tasks that decide


def _value(table: dict | None, key: tuple, default: float, seed: int) -> float:
    values = (table or {}).get(key, [default])
    return values[seed] if len(values) == 3 else values[0]


def fake_experiment(root, one_step: dict, standard: dict | None = None, goals: dict | None = None, **config) -> list:
    """Runs of tasks A-v5 and B-v5 (final evaluation at 100K) and MultiGoal-v0 (20K) for the
    four arms, seeds 0-2. ``one_step`` / ``standard``: {(task, arm): return per seed} (3 values
    or 1 for all), default 1000 on A and 500 on B; ``goals``: {arm: visits per protocol}."""
    folders = []
    for accounting, prefix in ARMS:
        arm = (accounting, prefix)
        for task, default in (("A-v5", 1000.0), ("B-v5", 500.0), ("MultiGoal-v0", -105.0)):
            for seed in range(3):
                pick = lambda table, key=(task, arm), d=default, i=seed: _value(table, key, d, i)  # noqa: E731
                step = 20_000 if task == "MultiGoal-v0" else 100_000
                row = {"step": step, "eval/standard_return_mean": pick(standard),
                       "eval/one_step_return_mean": pick(one_step)}  # fmt: skip
                if task == "MultiGoal-v0":
                    visits = (goals or {}).get(arm, BALANCED)
                    for protocol, counts in visits.items():
                        row |= {f"eval/{protocol}_goals_{g}": n for g, n in enumerate(counts)}
                run_config = {"env": task, "seed": seed, "prefix_network": prefix,
                              "surrogate_u0": accounting == "surrogate", "precision": "fp32"} | config  # fmt: skip
                folder = root / f"{task}-{accounting}-{prefix}-s{seed}"
                _fake_run(folder, run_config, [row])
                folders.append(str(folder))
    return folders


def decide(folders: list) -> str:
    proc = run_module("tools.entropy_decision", *folders, *TASKS)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def test_tail_only_wins_by_five_percent_on_one_step_and_keeps_the_shared_prefix(tmp_path):
    # One-step on A: tail 1200 against 1000 (scale 1100), B even: scores 1.045 / 0.955 = 1.095.
    tail_ahead = {("A-v5", ("tail", p)): [1200.0] for p in ("shared", "separate")}
    out = decide(fake_experiment(tmp_path, tail_ahead))
    assert "**Accounting: `tail`** (one-step score ratio 1.095 >= 1.05, lower on no task" in out
    assert "**Prefix network: `shared`** (one-step score ratio 1.000 is a tie; standard score ratio 1.000" in out
    assert "- A-v5: one-step 1200.0 is 120% of standard (met); SAC: 0 of 3 seeds, not checked" in out
    assert "- MultiGoal-v0 seed 0: goals 0/1/2/3 standard 5/5/5/5; one_step 5/5/5/5 (met)" in out
    assert "| A-v5 | tail | shared | 1000.0 +- 0.0 | 1200.0 +- 0.0 | 1.20 | 1000.0 / 1200.0, " in out


def test_a_task_below_the_seeds_std_keeps_the_surrogate(tmp_path):
    # Tail far ahead on A (ratio 1.093 overall) but 100 below on B with no spread between seeds.
    one_step = {("A-v5", ("tail", "shared")): [1500.0], ("B-v5", ("tail", "shared")): [400.0]}
    out = decide(fake_experiment(tmp_path, one_step))
    assert "**Accounting: `surrogate`** (one-step score ratio 1.093, but lower beyond the seeds' std on B-v5" in out
    # Within the pooled std (seeds 300-700 against 500): not a reason to refuse.
    one_step[("B-v5", ("tail", "shared"))] = [150.0, 350.0, 700.0]
    one_step[("B-v5", ("surrogate", "shared"))] = [300.0, 500.0, 700.0]
    out = decide(fake_experiment(tmp_path / "spread", one_step))
    assert "**Accounting: `tail`**" in out


def test_a_one_step_tie_is_decided_by_the_standard_protocol(tmp_path):
    standard = {("A-v5", ("tail", "shared")): [1200.0]}
    out = decide(fake_experiment(tmp_path, {}, standard))
    assert "**Accounting: `tail`** (one-step score ratio 1.000 is a tie; standard score ratio 1.095 >= 1.05" in out


def test_multigoal_vetoes_a_change_that_reaches_fewer_goals(tmp_path):
    tail_ahead = {("A-v5", ("tail", p)): [1200.0] for p in ("shared", "separate")}
    fewer = {("tail", "shared"): {"standard": (5, 5, 10, 0), "one_step": (5, 5, 5, 5)}}
    out = decide(fake_experiment(tmp_path, tail_ahead, goals=fewer))
    vetoed = "**Accounting: `surrogate`** (one-step score ratio 1.095, but MultiGoal-v0 vetoes: 3.50 distinct goals"
    assert vetoed in out


def test_the_accounting_is_decided_once_the_shared_prefix_arms_are_complete(tmp_path):
    tail_ahead = {("A-v5", ("tail", p)): [1200.0] for p in ("shared", "separate")}
    folders = fake_experiment(tmp_path, tail_ahead)
    separate = [f for f in folders if "-separate-" in f]
    proc = run_module("tools.entropy_decision", *[f for f in folders if f not in separate[-2:]], *TASKS)
    assert proc.returncode == 1, proc.stderr
    assert "**Accounting: `tail`** (one-step score ratio 1.095 >= 1.05, lower on no task" in proc.stdout
    assert "**Prefix network: not decided**: 2 trial(s) missing" in proc.stdout
    assert "- MultiGoal-v0 tail/separate seed 1\n- MultiGoal-v0 tail/separate seed 2" in proc.stdout
    assert "| A-v5 | tail | shared |" in proc.stdout and "| A-v5 | tail | separate |" not in proc.stdout
    assert "Goal for" not in proc.stdout  # the goal is the decided default's: both decisions
    # Without the separate arms at all, the accounting is decided the same way.
    alone = run_module("tools.entropy_decision", *[f for f in folders if f not in separate], *TASKS)
    assert alone.returncode == 1 and "**Accounting: `tail`**" in alone.stdout
    assert "**Prefix network: not decided**: 18 trial(s) missing" in alone.stdout


def test_nothing_is_decided_on_part_of_the_grid_across_precisions_or_with_a_run_twice(tmp_path):
    fp32 = fake_experiment(tmp_path / "fp32", {})
    bf16 = fake_experiment(tmp_path / "bf16", {}, precision="bf16")
    shared = [f for f in fp32 if "-shared-" in f]
    proc = run_module("tools.entropy_decision", *[f for f in fp32 if f != shared[-1]], *TASKS)
    assert proc.returncode == 1 and "not decided: 1 trial(s)" in proc.stdout  # a shared-prefix arm short
    assert "- MultiGoal-v0 tail/shared seed 2" in proc.stdout and "Accounting" not in proc.stdout
    proc = run_module("tools.entropy_decision", *[f for f in fp32 if "MultiGoal" not in f], *TASKS)
    assert proc.returncode == 1 and "- MultiGoal-v0 surrogate/shared seed 0" in proc.stdout  # the veto needs it
    proc = run_module("tools.entropy_decision", *fp32[:-1], bf16[-1], *TASKS)
    assert proc.returncode == 2 and "different precisions (bf16, fp32)" in proc.stderr
    proc = run_module("tools.entropy_decision", *fp32, bf16[-1], *TASKS)
    assert proc.returncode == 2 and "a second run of MultiGoal-v0 tail/separate seed 2" in proc.stderr
    assert "Traceback" not in proc.stderr
    copy = tmp_path / "copy" / Path(fp32[-1]).name  # a finished trial also kept in docs/runs: the same run
    shutil.copytree(fp32[-1], copy)
    alone, with_copy = (
        run_module("tools.entropy_decision", *fp32, *TASKS),
        run_module("tools.entropy_decision", *fp32, str(copy), *TASKS),
    )
    assert with_copy.returncode == alone.returncode == 0 and with_copy.stdout == alone.stdout


def test_a_task_without_runs_is_missing_and_a_run_of_another_task_is_refused(tmp_path):
    folders = fake_experiment(tmp_path, {})
    proc = run_module("tools.entropy_decision", *folders, "--tasks", "A-v5", "B-v5", "C-v5")
    assert proc.returncode == 1 and "not decided: 12 trial(s)" in proc.stdout  # 4 arms x 3 seeds of C-v5
    assert "- C-v5 surrogate/shared seed 0" in proc.stdout and "Accounting" not in proc.stdout
    proc = run_module("tools.entropy_decision", *folders, "--tasks", "A-v5")
    assert proc.returncode == 2 and "is a run of B-v5, not of a task that decides (A-v5; --tasks)" in proc.stderr
    proc = run_module("tools.entropy_decision", *folders)  # the default tasks: Hopper-v5 and HalfCheetah-v5
    assert proc.returncode == 2 and "is a run of A-v5" in proc.stderr and "Traceback" not in proc.stderr


def test_a_trial_without_an_evaluation_yet_counts_as_missing(tmp_path):
    folders = fake_experiment(tmp_path, {})
    (Path(folders[0]) / "metrics.csv").unlink()  # A-v5 surrogate/shared seed 0, stopped before its first evaluation
    proc = run_module("tools.entropy_decision", *folders, *TASKS)
    assert proc.returncode == 1 and "not decided: 1 trial(s)" in proc.stdout, proc.stderr
    assert "- A-v5 surrogate/shared seed 0" in proc.stdout
    (Path(folders[0]) / "config.json").unlink()
    proc = run_module("tools.entropy_decision", *folders, *TASKS)
    assert proc.returncode == 2 and "is not a run folder (no config.json)" in proc.stderr
