"""Learning curves of one or more runs, standard and one-step, mean and std over seeds.

    python -m training.plot RUN [RUN ...] --out FIG.png [--per-seed]
    python -m training.plot RUN [RUN ...] [--table] [--evaluations] [--diagnostics [--every STEPS]]

A RUN is a run folder, a ``metrics.csv``, or a sweep folder (``training.sweep``: its
trials, grouped by task and variant). Runs that differ only in their seed are grouped
into one curve (mean, shaded one std); runs of several tasks give one figure per task
(``FIG-TASK.png``). Seeds of one group are averaged over their common evaluations only:
a shorter seed cuts the curve, which the command says on stderr; ``--per-seed`` draws
each run whole, one line per seed, instead. ``--table`` prints, as markdown, the last
common evaluation of each group: mean and std over seeds of the seeds' mean returns, and
each seed's value. ``--evaluations`` prints every evaluation of each run, one row per
evaluation step: mean +- std over its episodes per protocol and the share of episodes
that reach the time limit. ``--diagnostics`` prints each run's decoupled-prefix
diagnostics (``diag/...``, logged with every evaluation) and alpha over training.

    python -m training.plot --models MODEL [MODEL ...] [--default NAME]

prints README's table of shipped models from their ``model.json`` cards (the
evaluations ``training.evaluate --record`` wrote), so the table is never typed by hand.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from model_format import ModelFolderError, read_card
from training.run.config import read_config_json
from training.run.eval_protocols import PROTOCOLS
from training.run.files import atomic_open
from training.run.metrics import METRICS_FILE, read_metrics


def _label(run: Path) -> str:
    trial_path = run / "trial.json"  # a trial of training.sweep: grouped by task and variant
    if trial_path.exists():
        trial = json.loads(trial_path.read_text())
        return f"{trial['task']} {trial['variant']}"
    config = read_config_json(run)
    if not config:
        return run.name
    if "algorithm" in config:  # a baseline run
        return f"{config['env']} SAC"
    extras = []
    if config.get("prefix_network", "shared") == "separate":
        extras.append("separate prefix")
    if not config.get("surrogate_u0", True):
        extras.append("no log N(u0)")
    if not config.get("straightening", True):
        extras.append("no straightening")
    if config.get("tail_steps", 1) == 0:
        extras.append("no tail")
    if config.get("eval_candidates", 4) == 1:
        extras.append("N=1")
    if config.get("precision", "fp32") == "bf16":
        extras.append("bf16")
    return config["env"] + " TRFP" + (f" ({', '.join(extras)})" if extras else "")


def expand_sweeps(runs: list[Path]) -> list[Path]:
    """Run folders, with a sweep folder (``sweep-NAME.json``) replaced by its trials that have metrics."""
    out: list[Path] = []
    for run in runs:
        sweeps = sorted(run.glob("sweep-*.json")) if run.is_dir() else []
        if not sweeps:
            out.append(run)
        for sweep in sweeps:
            trials = json.loads(sweep.read_text())["trials"]
            out += [Path(t["folder"]) for t in trials if (Path(t["folder"]) / METRICS_FILE).exists()]
    return list(dict.fromkeys(out))


def runs_by_task(runs: list[Path]) -> dict[str, list[Path]]:
    """Runs grouped by the env they trained on (``config.json``'s ``env``)."""
    groups: dict[str, list[Path]] = defaultdict(list)
    for run in runs:
        folder = run.parent if run.name == METRICS_FILE else run
        task = read_config_json(folder).get("env", "")
        groups[task].append(run)
    return dict(groups)


def load_curves(runs: list[Path]) -> dict[str, list[dict[str, np.ndarray]]]:
    """Curves grouped by label: each run gives step and per-protocol mean returns."""
    groups: dict[str, list[dict[str, np.ndarray]]] = defaultdict(list)
    for run in expand_sweeps(runs):
        folder = run.parent if run.name == METRICS_FILE else run
        rows = evaluated_rows(folder)
        curve = {"step": np.array([int(r["step"]) for r in rows]), "baseline": "eval/return_mean" in rows[0]}
        seed = read_config_json(folder).get("seed")
        curve["who"] = f"seed {seed}" if seed is not None else folder.name
        for protocol in PROTOCOLS:
            # A baseline run (training.baselines) has one protocol: drawn in both panels.
            column = f"eval/{protocol}_return_mean"
            column = column if column in rows[0] else "eval/return_mean"
            curve[protocol] = np.array([float(r[column]) for r in rows])
            # Share of episodes reaching the time limit, where the run logged it.
            share = column.replace("return_mean", "full_length")
            if all(r.get(share) for r in rows):
                curve[f"{protocol}_full_length"] = np.array([float(r[share]) for r in rows])
        groups[_label(folder)].append(curve)
    return groups


def evaluated_rows(folder: Path) -> list[dict[str, str]]:
    """The metrics rows of a run folder; none is an error naming what is missing."""
    rows = read_metrics(folder)
    if not rows:
        missing = "evaluations yet" if (folder / METRICS_FILE).exists() else METRICS_FILE
        raise ValueError(f"{folder} has no {missing}")
    return rows


def cut_curves(runs: list[Path]) -> list[str]:
    """One line per group whose seeds' curves the mean cuts: a seed with more
    evaluations than the group has in common (the plot's note without ``--per-seed``)."""
    notes = []
    for label, curves in load_curves(runs).items():
        common = min(len(c["step"]) for c in curves)
        longest = max(curves, key=lambda c: len(c["step"]))
        if len(longest["step"]) > common:
            notes.append(
                f"{label}: the mean over {len(curves)} seeds ends at {int(longest['step'][common - 1]):,} env steps,"
                f" their last common evaluation ({longest['who']} goes on to {int(longest['step'][-1]):,});"
                " --per-seed draws each run whole"
            )
    return notes


def plot(runs: list[Path], out: Path, title: str | None = None, per_seed: bool = False) -> Path:
    """Draw one panel per protocol and save to ``out`` (``.png`` added where it has no
    extension), written whole or not at all; returns the path written. Each group is its
    seeds' mean and std over their common evaluations, or with ``per_seed`` each run whole."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = load_curves(runs)
    fig, axes = plt.subplots(1, len(PROTOCOLS), figsize=(6 * len(PROTOCOLS), 4), sharey=True)
    for ax, protocol in zip(axes, PROTOCOLS):
        for label, curves in groups.items():
            if per_seed:
                for curve in curves:
                    # Markers: a seed with one evaluation so far is a point, not an empty line.
                    ax.plot(curve["step"], curve[protocol], marker="o", markersize=3, label=f"{label}, {curve['who']}")
                continue
            n = min(len(c["step"]) for c in curves)  # align seeds on their common evaluations
            steps = curves[0]["step"][:n]
            values = np.stack([c[protocol][:n] for c in curves])
            mean, std = values.mean(0), values.std(0)
            ax.plot(steps, mean, label=f"{label} ({len(curves)} seed{'s' if len(curves) > 1 else ''})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        name = "standard (K=4)" if protocol == "standard" else "one-step (K=1)"
        ax.set_title(f"{title + ': ' if title else ''}{name}")
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("evaluation return")
    axes[-1].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    out = out if out.suffix else out.with_suffix(".png")
    fmt = out.suffix[1:].lower()
    if fmt not in fig.canvas.get_supported_filetypes():
        plt.close(fig)
        raise ValueError(f"--out {out}: matplotlib cannot write .{fmt} files (use .png, .svg or .pdf)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(out) as handle:  # a full disk or a kill leaves the old figure whole
            fig.savefig(handle, dpi=120, format=fmt)
    except OSError as exc:
        raise ValueError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return out


def summary_table(runs: list[Path]) -> str:
    """Markdown table of each group's last common evaluation, over its seeds."""
    lines = [
        "| runs | seeds | env steps | standard (K=4, N=4) | one-step (K=1, N=4) | per seed (standard / one-step) |",
        "|---|---|---|---|---|---|",
    ]
    for label, curves in load_curves(runs).items():
        n = min(len(c["step"]) for c in curves)
        # A baseline (SAC, mean action) has one protocol: shown in the standard column.
        protocols = PROTOCOLS[:1] if curves[0]["baseline"] else PROTOCOLS
        finals = {p: np.array([c[p][n - 1] for c in curves]) for p in protocols}
        cells = [f"{finals[p].mean():.1f} +- {finals[p].std():.1f}" if p in finals else "-" for p in PROTOCOLS]
        for i, p in enumerate(PROTOCOLS):
            if p in finals and all(f"{p}_full_length" in c for c in curves):
                share = np.mean([c[f"{p}_full_length"][n - 1] for c in curves])
                cells[i] += f" ({100 * share:.0f}% of episodes reach the time limit)"
        per_seed = ", ".join(" / ".join(f"{finals[p][i]:.1f}" for p in protocols) for i in range(len(curves)))
        lines.append(
            f"| {label} | {len(curves)} | {int(curves[0]['step'][n - 1]):,} | {' | '.join(cells)} | {per_seed} |"
        )
    return "\n".join(lines)


def _evaluation_cell(row: dict | None, protocol: str) -> str:
    """``mean +- std (share%)`` of one evaluation and protocol ('-' where none)."""
    if row is None:
        return "-"
    prefix = f"eval/{protocol}_" if f"eval/{protocol}_return_mean" in row else "eval/"  # a baseline: one protocol
    cell = f"{float(row[prefix + 'return_mean']):.1f} +- {float(row[prefix + 'return_std']):.1f}"
    share = row.get(prefix + "full_length")
    return cell + (f" ({100 * float(share):.0f}%)" if share else "")


def evaluations_table(runs: list[Path]) -> str:
    """Markdown table of every evaluation of each run: a row per evaluation step, for each
    run its standard and one-step ``mean +- std`` over episodes (the share of episodes
    that reach the time limit), '-' where a run has no evaluation at that step."""
    logs = []
    for run in expand_sweeps(runs):
        folder = run.parent if run.name == METRICS_FILE else run
        rows = evaluated_rows(folder)
        seed = read_config_json(folder).get("seed", "-")
        logs.append((_label(folder), seed, {int(r["step"]): r for r in rows}))
    one_label = len({label for label, _, _ in logs}) == 1
    columns = []
    for label, seed, _ in logs:
        name = "" if len(logs) == 1 else f"seed {seed} " if one_label else f"{label} s{seed} "
        columns += [f"{name}standard", f"{name}one-step"]
    lines = ["| env steps | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for step in sorted({step for _, _, by_step in logs for step in by_step}):
        cells = [_evaluation_cell(by_step.get(step), p) for _, _, by_step in logs for p in PROTOCOLS]
        lines.append(f"| {step:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# The decoupled-prefix diagnostics (training.algo.diagnostics) and alpha, as tabulated.
DIAGNOSTICS = (
    ("diag/residual_t0", "residual t=0", "{:.3f}"),
    ("diag/residual_prefix_end", "residual t=(K-L)/K", "{:.3f}"),
    ("diag/one_step_gap", "one-step gap", "{:.3f}"),
    ("diag/rl_fm_grad_ratio", "RL/fm grad ratio", "{:.2f}"),
    ("diag/rl_fm_grad_cosine", "cosine", "{:.2f}"),
    ("diag/surrogate_log_prob", "surrogate log p", "{:.2f}"),
    ("diag/mc_log_prob", "MC log p", "{:.2f}"),
    ("train/alpha", "alpha", "{:.4f}"),
)


def diagnostics_table(runs: list[Path], every: int = 0) -> str:
    """Markdown table of each run's diagnostics at its evaluations (at multiples of
    ``every`` env steps when given); '-' where a run did not log one (the gradient ratio
    exists only with a shared prefix network)."""
    lines = [
        "| run | seed | step | " + " | ".join(title for _, title, _ in DIAGNOSTICS) + " |",
        "|---|---|---|" + "---|" * len(DIAGNOSTICS),
    ]
    for run in expand_sweeps(runs):
        folder = run.parent if run.name == METRICS_FILE else run
        seed = read_config_json(folder).get("seed", "-")
        rows = evaluated_rows(folder)
        for row in rows:
            step = int(row["step"])
            if every and step % every:
                continue
            cells = [form.format(float(row[key])) if row.get(key) else "-" for key, _, form in DIAGNOSTICS]
            lines.append(f"| {_label(folder)} | {seed} | {step:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def models_table(models: list[Path], default: str | None = None) -> str:
    """Markdown table of shipped model folders: budget, both protocols' recorded returns
    (with the share of episodes reaching the time limit, or MultiGoal-v0's goal visits),
    episodes per protocol and training wall time, one row per folder in the order given."""
    lines = [
        "| model | env steps | episodes | standard (K=4, N=4) | one-step (K=1, N=4) | wall time |",
        "|---|---|---|---|---|---|",
    ]
    for folder in models:
        card = read_card(folder)
        missing = [p for p in PROTOCOLS if p not in card.eval]
        if missing:
            raise ValueError(f"{folder}: model.json records no {' or '.join(missing)} evaluation")
        cells = []
        for result in (card.eval[p] for p in PROTOCOLS):
            cell = f"{result.return_mean:.1f} +- {result.return_std:.1f}"
            if result.goals is not None:  # MultiGoal-v0: episodes ending at goals 0-3, at none
                cell += " (goals " + " / ".join(str(result.goals.get(g, 0)) for g in ("0", "1", "2", "3", "none")) + ")"
            elif result.full_length is not None:
                cell += f" ({100 * result.full_length:.0f}% full length)"
            cells.append(cell)
        episodes = " / ".join(sorted({str(card.eval[p].episodes) for p in PROTOCOLS}))
        name = f"`{card.name}`" + (" (default)" if card.name == default else "")
        wall = f"{card.training.wall_time_s / 60:.1f} min"
        lines.append(f"| {name} | {card.training.env_steps:,} | {episodes} | {' | '.join(cells)} | {wall} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog="python -m training.plot", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "runs", nargs="+", type=Path, help="run folders or metrics.csv files (model folders with --models)"
    )
    parser.add_argument("--out", type=Path, default=None, help="PNG file to write")
    parser.add_argument("--title", default=None, help="title prefix")
    parser.add_argument(
        "--per-seed", action="store_true", help="--out: each run whole, not the seeds' mean over common evaluations"
    )
    parser.add_argument("--table", action="store_true", help="print the markdown summary of the last evaluation")
    parser.add_argument("--evaluations", action="store_true", help="print every evaluation of each run as markdown")
    parser.add_argument(
        "--diagnostics", action="store_true", help="print each run's decoupled-prefix diagnostics as markdown"
    )
    parser.add_argument(
        "--every", type=int, default=0, metavar="STEPS", help="--diagnostics at multiples of STEPS only"
    )
    parser.add_argument(
        "--models", action="store_true", help="the folders are model folders: print the shipped-models table"
    )
    parser.add_argument("--default", default=None, metavar="NAME", help="--models: the model to mark (default)")
    args = parser.parse_args(argv)
    if args.models:
        if args.out is not None or args.table or args.evaluations or args.diagnostics or args.every:
            print(
                "error: --models prints the model table only; give no --out, --table, --evaluations, "
                "--diagnostics or --every",
                file=sys.stderr,
            )
            return 2
        try:
            print(models_table(args.runs, args.default))
        except (ValueError, ModelFolderError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.out is None and not (args.table or args.evaluations or args.diagnostics):
        print("error: give --out FIG.png, --table, --evaluations, --diagnostics, or several", file=sys.stderr)
        return 2
    if args.per_seed and args.out is None:
        print("error: --per-seed draws curves: give --out FIG.png", file=sys.stderr)
        return 2
    if args.every < 0:
        print(f"error: --every must be 0 or more, got {args.every}", file=sys.stderr)
        return 2
    try:
        if args.table:
            print(summary_table(args.runs))
        if args.evaluations:
            print(evaluations_table(args.runs))
        if args.diagnostics:
            print(diagnostics_table(args.runs, args.every))
        if args.out is not None:
            by_task = runs_by_task(expand_sweeps(args.runs))
            if len(by_task) == 1:
                print(f"wrote {plot(args.runs, args.out, args.title, args.per_seed)}")
            for task, runs in by_task.items() if len(by_task) > 1 else ():  # curves per task
                out = args.out.with_name(f"{args.out.stem}-{task}{args.out.suffix}")
                print(f"wrote {plot(runs, out, f'{args.title}: {task}' if args.title else task, args.per_seed)}")
            for note in [] if args.per_seed else cut_curves(args.runs):
                print(f"note: {note}", file=sys.stderr)
    except (ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
