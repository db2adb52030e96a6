"""training.evaluate: a model folder offline over a K x N grid, and recording into its card."""

from __future__ import annotations

import json
import shutil

from model_format import load_card, read_card
from tests.conftest import SERVED_MODEL, call_main, run_module
from training.evaluate import main as evaluate_main
from training.run.eval_protocols import EVAL_SEED_OFFSET


def test_offline_evaluation_grid(tiny_model):
    proc = run_module(
        "training.evaluate", str(tiny_model), "--episodes", "2", "--steps", "1", "4", "--candidates", "1", "--json"
    )
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    assert [(r["steps"], r["candidates"], r["nfe"]) for r in rows] == [(1, 1, 1), (4, 1, 7)]
    assert all(sum(r["goals"].values()) == 2 and 0 <= r["full_length"] <= 1 for r in rows)  # MultiGoal-v0 visits
    bad = run_module("training.evaluate", str(tiny_model.parent / "missing"))
    assert bad.returncode == 2 and "missing: no model.json" in bad.stderr and "Traceback" not in bad.stderr
    for args, message in [
        (["--steps", "1", "0"], "--steps must be from 1 to 1000"),
        (["--steps", "100000000"], "--steps must be from 1 to 1000"),  # hours of one episode
        (["--candidates", "0"], "--candidates must be from 1 to 1024"),
        (["--candidates", "1000000000000"], "--candidates must be from 1 to 1024"),  # terabytes of noise
        (["--episodes", "0"], "--episodes must be at least 1"),
        (["--seed", "-1"], "--seed must be 0 or more"),
    ]:
        code, err = call_main(evaluate_main, str(tiny_model), *args)
        assert code == 2 and message in err, err


def test_a_card_that_disagrees_with_its_graphs_is_refused_in_one_line(tiny_model, tmp_path):
    import hashlib

    model = tmp_path / "MultiGoal-v0"
    shutil.copytree(tiny_model, model)
    card = json.loads((model / "model.json").read_text())
    (model / "model.json").write_text(json.dumps(card | {"obs_dim": 5}))  # edited by hand
    code, err = call_main(evaluate_main, str(model), "--episodes", "1")
    assert code == 2 and "the actor graph takes obs of width 2; the card says 5" in err, err
    (model / "model.json").write_text(json.dumps(card))
    garbage = b"not an ONNX graph"  # whose sha256 the card records: only ONNX Runtime can tell
    (model / "critic.onnx").write_bytes(garbage)
    card["files"]["critic.onnx"] = hashlib.sha256(garbage).hexdigest()
    (model / "model.json").write_text(json.dumps(card))
    code, err = call_main(evaluate_main, str(model), "--episodes", "1")
    assert code == 2 and "critic.onnx: ONNX Runtime cannot load it" in err, err


def test_evaluate_record_writes_both_protocols_into_the_card_and_nothing_else(tiny_model, tmp_path):
    model = tmp_path / "MultiGoal-v0"
    shutil.copytree(tiny_model, model)
    before = read_card(model)
    onnx = {name: (model / name).read_bytes() for name in before.files}
    args = ["--steps", "4", "1", "--candidates", "4", "--episodes", "3", "--seed", "1000"]
    proc = run_module("training.evaluate", str(model), *args, "--record", "--json", check=True)
    rows = {(r["steps"], r["candidates"]): r for r in json.loads(proc.stdout)}
    after = load_card(model)  # the file hashes still hold
    for protocol, k in (("standard", before.sampler.steps), ("one_step", 1)):
        result, row = after.eval[protocol], rows[(k, 4)]
        assert (result.steps, result.candidates, result.episodes) == (k, 4, 3)
        assert (result.return_mean, result.return_std, result.full_length) == (
            row["return_mean"],
            row["return_std"],
            row["full_length"],
        )
        assert result.first_env_seed == 1000 + EVAL_SEED_OFFSET
        assert result.goals == row["goals"] and sum(result.goals.values()) == 3  # MultiGoal-v0 visits
    assert after.model_copy(update={"eval": before.eval}) == before  # only eval changed
    assert {name: (model / name).read_bytes() for name in before.files} == onnx
    # The same grid with the card's seeds gives the same numbers: the record is the evaluation.
    again = json.loads(run_module("training.evaluate", str(model), *args, "--json", check=True).stdout)
    assert again[0]["return_mean"] == after.eval["standard"].return_mean
    # A grid without one protocol is refused before it runs, and the card is untouched.
    card_bytes = (model / "model.json").read_bytes()
    bad = run_module("training.evaluate", str(model), "--steps", "4", "--candidates", "4", "--record")
    assert bad.returncode == 2 and "--record needs the one_step protocol's K=1 N=4" in bad.stderr
    assert (model / "model.json").read_bytes() == card_bytes and not list(model.glob(".*tmp*"))


def test_the_default_seed_is_a_fresh_evaluation(tmp_path):
    # Not the seed-0 run's own evaluation seeds (100000 on), on which its best/ was chosen.
    model = tmp_path / "MultiGoal-v0"
    shutil.copytree(SERVED_MODEL, model)
    code, err = call_main(
        evaluate_main, str(model), "--steps", "4", "1", "--candidates", "4", "--episodes", "1", "--record"
    )
    assert code == 0, err
    card = load_card(model)
    assert card.eval["standard"].first_env_seed == card.eval["one_step"].first_env_seed == 1000 + EVAL_SEED_OFFSET
