"""Evaluate a model folder offline (ONNX Runtime, no server) over a grid of K and N.

    python -m training.evaluate models/Hopper-v5 --steps 4 1 --candidates 1 4 --episodes 10

Uses the evaluation seeds of ``training.train`` for ``--seed`` (env seeds seed + 100000 +
episode), the tail dropped as in the paper's evaluation; prints one row per (K, N) with the
return's mean and std, and the NFE per action. ``--json`` prints the rows as JSON. The
default ``--seed 1000`` is a fresh evaluation: env seeds 101000 on, which the training
evaluations of runs with seeds below 1000 never used (their ``best/`` snapshot was chosen
on their own); pass a run's ``--seed`` to repeat its training evaluations.

``--record`` writes the two protocols' rows (K = the model's K and K = 1, at the N of the
card's evaluation, 4 by default) into the folder's ``model.json`` as its ``eval``, with
the episodes and env seeds used (and the goal visits on MultiGoal-v0); the ONNX files are
untouched and the card is replaced atomically (a serving process picks it up on its next
reload):

    python -m training.evaluate models/Walker2d-v5 --steps 4 1 --candidates 4 1 --episodes 50 --seed 1000 --record
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from envs import UsageError, make_env, run_episodes, summarize
from model_format import CARD_FILE, EvalResult, ModelFolderError, load_card
from training.run.config import check_flags
from training.run.eval_protocols import EVAL_SEED_OFFSET, PROTOCOLS, protocol_steps
from training.run.files import atomic_write_text

# Bounds on a grid cell: far past any protocol, short of a typo's hours or terabytes.
MAX_STEPS, MAX_CANDIDATES = 1000, 1024
# The default --seed: env seeds 101000 on, which no training evaluation of a run seeded below
# 1000 used (docs/checkpoints.md: report a best/ snapshot on other seeds than it was chosen on).
FRESH_SEED = 1000


def evaluate_grid(folder: Path, steps: list[int], candidates: list[int], episodes: int, seed: int) -> list[dict]:
    """One row per (K, N), each over the same ``episodes`` seeds: its NFE per action and
    ``envs.summarize``'s fields (``model_format.EvalResult``'s)."""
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
            nfe = policy.act(np.zeros((1, policy.card.obs_dim), np.float32), k, n).nfe
            count_goals = policy.card.env_id == "MultiGoal-v0"
            rows.append({"nfe": nfe} | summarize(results, k, n, seed + EVAL_SEED_OFFSET, max_steps, count_goals))
    env.close()
    return rows


def protocol_cells(card, steps: list[int], candidates: list[int]) -> dict[str, tuple[int, int]]:
    """(K, N) of each protocol for ``--record``: the model's K and 1, at the N of the
    card's evaluation (4 where it has none); refused unless the grid holds both."""
    cells = {}
    for protocol in PROTOCOLS:
        k = protocol_steps(card.sampler.steps, protocol)
        n = card.eval[protocol].candidates if protocol in card.eval else 4
        if k not in steps or n not in candidates:
            raise UsageError(
                f"--record needs the {protocol} protocol's K={k} N={n} in the grid: "
                f"add {k} to --steps and {n} to --candidates"
            )
        cells[protocol] = (k, n)
    return cells


def record(
    folder: Path, rows: list[dict], cells: dict[str, tuple[int, int]], episodes: int, seed: int
) -> dict[str, EvalResult]:
    """Write the rows of ``cells`` (``protocol_cells``) into ``model.json`` as its ``eval``
    (atomically, the file hashes checked first); returns what was recorded."""
    card = load_card(folder)
    recorded = {}
    for protocol, (k, n) in cells.items():
        row = next(r for r in rows if (r["steps"], r["candidates"]) == (k, n))
        recorded[protocol] = EvalResult(**{name: row[name] for name in EvalResult.model_fields})
    updated = card.model_copy(update={"eval": card.eval | recorded})
    atomic_write_text(folder / CARD_FILE, updated.model_dump_json(indent=2) + "\n")
    return recorded


def main(argv: list[str] | None = None) -> int:
    """Entry point; a bad folder or env prints one line and exits 2."""
    p = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="a model folder (model.json + ONNX files)")
    p.add_argument("--steps", type=int, nargs="+", default=[4, 1], help="K values to evaluate (tail dropped)")
    p.add_argument("--candidates", type=int, nargs="+", default=[4, 1], help="N values (Q-guided selection)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per (K, N)")
    p.add_argument(
        "--seed",
        type=int,
        default=FRESH_SEED,
        help=f"training seed whose evaluation seeds to use (default {FRESH_SEED}: fresh episodes, env seeds "
        f"{FRESH_SEED + EVAL_SEED_OFFSET} on; a run's own --seed repeats its training evaluations)",
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--record", action="store_true", help="write both protocols' results into the folder's model.json")
    args = p.parse_args(argv)
    checks = [
        (1 <= min(args.steps) <= max(args.steps) <= MAX_STEPS, f"--steps must be from 1 to {MAX_STEPS}"),
        (
            1 <= min(args.candidates) <= max(args.candidates) <= MAX_CANDIDATES,
            f"--candidates must be from 1 to {MAX_CANDIDATES}",
        ),
        (args.episodes >= 1, "--episodes must be at least 1"),
        (args.seed >= 0, "--seed must be 0 or more"),
    ]
    try:
        check_flags(checks, UsageError)
        # A grid that cannot be recorded is refused before it runs.
        cells = protocol_cells(load_card(args.model), args.steps, args.candidates) if args.record else None
        rows = evaluate_grid(args.model, args.steps, args.candidates, args.episodes, args.seed)
        recorded = record(args.model, rows, cells, args.episodes, args.seed) if cells else {}
    except (ModelFolderError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{args.model} over {args.episodes} episodes (tail dropped)")
    for r in rows:
        line = f"  K={r['steps']} N={r['candidates']:<3} NFE {r['nfe']:<4} return {r['return_mean']:.1f}"
        line += f" +- {r['return_std']:.1f}"
        if r["full_length"] is not None:
            line += f", {100 * r['full_length']:.0f}% of episodes reach the time limit"
        if r["goals"] is not None:
            line += ", goals " + " ".join(f"{g}:{c}" for g, c in r["goals"].items())
        print(line)
    for protocol, result in recorded.items():
        print(f"recorded eval.{protocol} (K={result.steps} N={result.candidates}) in {args.model / CARD_FILE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
