"""training.plot: learning curves, the seeds' table and the diagnostics table from run logs."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from tests.conftest import PYTHON, REPO, call_main, run_module
from training.run.metrics import read_metrics


def test_plot_draws_learning_curves(tiny_run, tmp_path):
    out = tmp_path / "curves.png"
    proc = run_module("training.plot", str(tiny_run), str(tiny_run / "metrics.csv"), "--out", str(out), check=True)
    assert "wrote" in proc.stdout and out.stat().st_size > 10_000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = run_module("training.plot", str(tmp_path), "--out", str(tmp_path / "x.png"))
    assert bad.returncode == 2 and "has no metrics.csv" in bad.stderr


def test_plot_table_gives_mean_and_std_over_seeds(tiny_run, tmp_path):
    import csv

    rows = read_metrics(tiny_run)
    finals = []
    for seed, shift, share in ((0, 0.0, "0.5"), (1, 10.0, "1.0")):
        run = tmp_path / f"run-s{seed}"
        run.mkdir()
        config = json.loads((tiny_run / "config.json").read_text()) | {"seed": seed}
        (run / "config.json").write_text(json.dumps(config))
        shifted = [r | {"eval/standard_return_mean": str(float(r["eval/standard_return_mean"]) + shift)} for r in rows]
        shifted[-1]["eval/standard_full_length"] = share
        with open(run / "metrics.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(shifted)
        finals.append(float(shifted[-1]["eval/standard_return_mean"]))
    proc = run_module("training.plot", str(tmp_path / "run-s0"), str(tmp_path / "run-s1"), "--table", check=True)
    row = next(line for line in proc.stdout.splitlines() if "TRFP" in line)
    mean_std = f"{np.mean(finals):.1f} +- {np.std(finals):.1f}"
    assert f"| 2 | {int(rows[-1]['step']):,} | {mean_std} (75% of episodes reach the time limit) |" in row
    assert run_module("training.plot", str(tiny_run)).returncode == 2  # neither --out nor --table


def test_plot_diagnostics_tabulates_every_evaluation_from_the_log(tiny_run):
    from training.plot import DIAGNOSTICS, diagnostics_table

    rows = read_metrics(tiny_run)
    proc = run_module("training.plot", str(tiny_run), "--diagnostics", check=True)
    lines = [line for line in proc.stdout.splitlines() if "TRFP" in line]
    assert len(lines) == len(rows)
    for line, row in zip(lines, rows):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == "0" and cells[2] == f"{int(row['step']):,}"
        assert cells[3:] == [form.format(float(row[key])) if row.get(key) else "-" for key, _, form in DIAGNOSTICS]
    assert cells[3] != "-" and cells[-1] != "-"  # the residual and alpha are logged
    every = int(rows[-1]["step"])
    assert len(diagnostics_table([tiny_run], every).splitlines()) == 2 + 1
    bad = run_module("training.plot", str(tiny_run), "--diagnostics", "--every", "-5")
    assert bad.returncode == 2 and "--every must be 0 or more" in bad.stderr


def test_plot_evaluations_lists_every_evaluation_of_each_seed(tiny_run, tmp_path):
    import csv

    rows = read_metrics(tiny_run)
    for seed in (0, 1):
        run = tmp_path / f"run-s{seed}"
        run.mkdir()
        config = json.loads((tiny_run / "config.json").read_text()) | {"seed": seed}
        (run / "config.json").write_text(json.dumps(config))
        kept = rows if seed == 0 else rows[:1]  # seed 1 has logged its first evaluation only
        kept = [r | {"eval/one_step_full_length": "0.25"} for r in kept]
        with open(run / "metrics.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(kept[0]))
            writer.writeheader()
            writer.writerows(kept)
    proc = run_module("training.plot", str(tmp_path / "run-s0"), str(tmp_path / "run-s1"), "--evaluations", check=True)
    lines = proc.stdout.splitlines()
    assert lines[0] == "| env steps | seed 0 standard | seed 0 one-step | seed 1 standard | seed 1 one-step |"
    assert len(lines) == 2 + len(rows)
    for line, row in zip(lines[2:], rows):
        standard = f"{float(row['eval/standard_return_mean']):.1f} +- {float(row['eval/standard_return_std']):.1f}"
        standard += f" ({100 * float(row['eval/standard_full_length']):.0f}%)"  # the trainer logs it
        one_step = f"{float(row['eval/one_step_return_mean']):.1f} +- {float(row['eval/one_step_return_std']):.1f}"
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[:3] == [f"{int(row['step']):,}", standard, f"{one_step} (25%)"], line
        assert cells[3:] == ([standard, f"{one_step} (25%)"] if row is rows[0] else ["-", "-"]), line
    single = run_module("training.plot", str(tiny_run), "--evaluations", check=True).stdout.splitlines()
    assert single[0] == "| env steps | standard | one-step |" and len(single) == 2 + len(rows)


def test_a_damaged_metrics_file_is_named_with_its_line(tiny_run, tmp_path):
    from training.plot import main
    from training.run.metrics import MetricsError

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    text = (run / "metrics.csv").read_text()
    header, first, second = text.splitlines()[:3]
    for damaged, words in [
        (f"{header}\n{first}\n{second[: len(second) // 2]}\n", "line 3: not the"),  # a cut last row
        (f"{header}\nabc{first[first.index(',') :]}\n", "line 2: step 'abc' is not a whole number"),
        ("\x8a\x00\xff binary", "is not a text CSV file"),
    ]:
        (run / "metrics.csv").write_bytes(damaged.encode("latin-1") if "binary" in damaged else damaged.encode())
        with pytest.raises(MetricsError, match=re.escape(words)):
            read_metrics(run)
        code, err = call_main(main, str(run), "--table")
        assert code == 2 and str(run / "metrics.csv") in err and words in err, err
    (run / "metrics.csv").write_text(header + "\n")
    code, err = call_main(main, str(run), "--table")
    assert code == 2 and "has no evaluations yet" in err, err


def test_a_figure_is_written_whole_or_the_old_one_is_kept(tiny_run, tmp_path):
    import resource

    out = tmp_path / "fig.png"
    out.write_bytes(b"the old figure")

    def small_files() -> None:  # a full disk, in effect: writes past 20 KB fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    proc = subprocess.run(
        [PYTHON, "-m", "training.plot", str(tiny_run), "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120, preexec_fn=small_files,
    )  # fmt: skip
    assert proc.returncode == 2 and f"cannot write {out}" in proc.stderr, proc.stderr
    assert out.read_bytes() == b"the old figure" and sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]
    wrote = run_module("training.plot", str(tiny_run), "--out", str(tmp_path / "curves"), check=True)
    assert wrote.stdout.strip() == f"wrote {tmp_path / 'curves.png'}" and (tmp_path / "curves.png").exists()


def _seed_runs(tiny_run, tmp_path, lengths: dict[int, int]) -> list:
    """Copies of ``tiny_run`` as seeds of one group, each cut to its number of evaluations."""
    import csv

    rows = read_metrics(tiny_run)
    runs = []
    for seed, n in lengths.items():
        run = tmp_path / f"run-s{seed}"
        run.mkdir()
        config = json.loads((tiny_run / "config.json").read_text()) | {"seed": seed}
        (run / "config.json").write_text(json.dumps(config))
        with open(run / "metrics.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows[:n])
        runs.append(run)
    return runs


def test_per_seed_draws_each_run_whole_and_the_mean_says_where_it_is_cut(tiny_run, tmp_path, monkeypatch):
    import matplotlib.axes

    from training import plot as plot_module

    rows = read_metrics(tiny_run)
    assert len(rows) >= 2
    runs = _seed_runs(tiny_run, tmp_path, {0: len(rows), 1: 1})
    drawn = []
    original = matplotlib.axes.Axes.plot

    def recording_plot(ax, x, *args, **kwargs):
        drawn.append((len(x), kwargs["label"]))
        return original(ax, x, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", recording_plot)
    plot_module.plot(runs, tmp_path / "each.png", per_seed=True)
    lengths = {label.rsplit(", ", 1)[1]: n for n, label in drawn}
    assert lengths == {"seed 0": len(rows), "seed 1": 1}  # each seed whole, in both panels
    drawn.clear()
    plot_module.plot(runs, tmp_path / "mean.png")
    assert {n for n, _ in drawn} == {1}  # the mean over the one common evaluation
    monkeypatch.undo()
    proc = run_module("training.plot", *map(str, runs), "--out", str(tmp_path / "cli.png"), check=True)
    assert f"ends at {int(rows[0]['step']):,} env steps" in proc.stderr
    assert f"seed 0 goes on to {int(rows[-1]['step']):,}" in proc.stderr
    quiet = run_module("training.plot", *map(str, runs), "--out", str(tmp_path / "cli.png"), "--per-seed", check=True)
    assert "note:" not in quiet.stderr
    refused = run_module("training.plot", *map(str, runs), "--table", "--per-seed")
    assert refused.returncode == 2 and "--per-seed draws curves" in refused.stderr
