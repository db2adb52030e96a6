"""ONNX export: parity with PyTorch, refusals, sizes."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import shutil

import numpy as np
import pytest
import torch

from model_format import POLICY_FILE, ModelCard, read_card, transport_plan
from model_format.runtime import OnnxPolicy
from tests.conftest import REPO, SERVED_MODEL, call_main, run_module
from training.algo.agent import TRFPAgent
from training.algo.flow import score_candidates
from training.algo.onnx_graphs import policy_model
from training.export import PARITY_TOLERANCE, build_networks, check_parity, export_run, parity_gap, require_parity
from training.run.checkpoint import MANIFEST_FILE, checkpoint_dir, load_checkpoint, load_config, save_checkpoint
from training.run.config import TrainConfig


@pytest.fixture(scope="module")
def torch_and_onnx(tiny_run, tiny_model):
    actor, critic = build_networks(load_config(tiny_run), load_checkpoint(tiny_run)[0])
    return actor, critic, OnnxPolicy(tiny_model)


def _torch_candidates(actor, critic, policy, obs, noise, plan, tail_noise=None):
    low, high = torch.tensor(policy.card.action.low), torch.tensor(policy.card.action.high)
    actions, scores = score_candidates(
        actor,
        critic,
        torch.from_numpy(obs),
        torch.from_numpy(noise),
        plan,
        (high - low) / 2,
        (high + low) / 2,
        None if tail_noise is None else torch.from_numpy(tail_noise),
    )
    return actions.numpy(), scores.numpy()


@pytest.mark.parametrize("steps", [1, 2, 4, 8])
@pytest.mark.parametrize("candidates", [1, 4, 16])
def test_onnx_matches_pytorch(torch_and_onnx, steps, candidates):
    actor, critic, policy = torch_and_onnx
    rng = np.random.default_rng(steps * 100 + candidates)
    obs = (rng.standard_normal((5, 2)) * 3).astype(np.float32)
    noise = rng.standard_normal((5, candidates, 2)).astype(np.float32)
    plan = transport_plan(steps, policy.card.sampler, stochastic=False)
    cands, scores = _torch_candidates(actor, critic, policy, obs, noise, plan)
    # policy.onnx: the whole sampler in one ONNX Runtime call.
    action, q = policy.policy.run(None, {"obs": obs, "noise": noise, "steps": np.array(steps, np.int64)})
    assert parity_gap(action, cands, scores) <= 1e-5
    np.testing.assert_allclose(q, scores.max(axis=1), atol=1e-4, rtol=1e-5)
    # actor.onnx driven step by step in numpy.
    stepped, stepped_q = policy.sample_with_step_graph(obs, noise, plan)
    assert parity_gap(stepped, cands, scores) <= 1e-5
    np.testing.assert_allclose(stepped_q, scores.max(axis=1), atol=1e-4, rtol=1e-5)


def test_parity_gap_tolerates_only_ties():
    cands = np.array([[[0.0, 0.0], [1.0, 1.0]]])
    assert parity_gap(np.array([[1.0, 1.0]]), cands, np.array([[-5.0, -4.0]])) == 0.0
    assert parity_gap(np.array([[0.0, 0.0]]), cands, np.array([[-5.0, -4.0]])) == 1.0  # not a tie
    assert parity_gap(np.array([[0.0, 0.0]]), cands, np.array([[-4.00001, -4.0]])) == 0.0  # a float32 tie


def test_parity_gap_refuses_an_action_that_is_not_finite():
    cands = np.array([[[0.0, 0.0], [1.0, 1.0]]])
    # NaN drops out of min and max, and NaN > bound is False: it must read as infinitely far.
    assert parity_gap(np.array([[np.nan, 1.0]]), cands, np.array([[-5.0, -4.0]])) == np.inf


def _agent_with_box(seed: int, low, high) -> tuple[TRFPAgent, ModelCard]:
    card = read_card(SERVED_MODEL)  # MultiGoal-v0: 2-d observations and actions
    card = card.model_copy(update={"action": card.action.model_copy(update={"low": low, "high": high})})
    torch.manual_seed(seed)
    config = TrainConfig(hidden_sizes=(16, 16))
    agent = TRFPAgent(config, card.obs_dim, np.array(low), np.array(high), torch.device("cpu"))
    return agent, card


def _parity_of(agent: TRFPAgent, card: ModelCard, graph_fields=None):
    graph = policy_model(graph_fields or agent.fields, agent.critic, card, {}).SerializeToString()
    return check_parity(agent.fields, agent.critic, card, {POLICY_FILE: graph})


def test_parity_allows_float32_rounding_of_large_weights_and_refuses_a_wrong_graph():
    # Weights grow over a long run, and float32's rounding with them: here float32 PyTorch
    # is itself more than the 1e-5 floor away from float64, so a correct float32 graph
    # can be too, and the allowance follows the rounding.
    agent, card = _agent_with_box(1, [-1.0, -1.0], [1.0, 1.0])
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.mul_(6.0)
    correct = _parity_of(agent, card)
    assert correct.ok and correct.allowed > PARITY_TOLERANCE
    wrong = copy.deepcopy(agent.fields)
    with torch.no_grad():
        wrong.sde.linear_layers()[-1].bias[0] += 1e-3
    refused = _parity_of(agent, card, wrong)
    assert not refused.ok and refused.gap > 10 * correct.allowed
    with pytest.raises(RuntimeError, match="differs from PyTorch"):
        require_parity(refused, "policy.onnx")


def test_parity_is_measured_per_dimension_of_the_box():
    # A wide dimension's rounding (1e3 times a narrow one's, in absolute terms) must not
    # hide an error on the narrow one: gaps are in half-widths of each dimension.
    agent, card = _agent_with_box(0, [-1000.0, -1.0], [1000.0, 1.0])
    assert _parity_of(agent, card).ok
    wrong = copy.deepcopy(agent.fields)
    with torch.no_grad():
        wrong.sde.linear_layers()[-1].bias[1] += 3e-5  # one Heun step moves u by ~3e-5
    refused = _parity_of(agent, card, wrong)
    assert not refused.ok
    assert refused.gap == pytest.approx(3e-5, rel=0.3)


def test_stochastic_sampler_matches_pytorch(torch_and_onnx):
    actor, critic, policy = torch_and_onnx
    rng = np.random.default_rng(7)
    obs = rng.standard_normal((3, 2)).astype(np.float32)
    noise = rng.standard_normal((3, 4, 2)).astype(np.float32)
    plan = transport_plan(4, policy.card.sampler, stochastic=True)
    tail = rng.standard_normal((1, 3, 4, 2)).astype(np.float32)
    cands, scores = _torch_candidates(actor, critic, policy, obs, noise, plan, tail)
    actions, _ = policy.sample_with_step_graph(obs, noise, plan, tail)
    assert parity_gap(actions, cands, scores) <= 1e-5


def test_card_records_the_run(tiny_run, tiny_model):
    card, config = read_card(tiny_model), load_config(tiny_run)
    assert card.sampler.steps == config.flow_steps and card.sampler.tail == config.tail_steps
    assert card.training.env_steps == 400 and card.training.seed == 0 and card.training.finished
    assert card.eval["standard"].steps == 4 and card.eval["one_step"].steps == 1
    assert all(0 <= card.eval[p].full_length <= 1 for p in ("standard", "one_step"))
    assert card.action.low == [-1.0, -1.0] and card.action.high == [1.0, 1.0]


def test_default_size_model_is_well_under_two_megabytes(tmp_path):
    run = tmp_path / "run"
    args = ["--env", "Walker2d-v5", "--steps", "40", "--learning-starts", "30", "--eval-every", "40"]
    run_module("training.train", *args, "--eval-episodes", "1", "--out", str(run), check=True)
    card = export_run(run, tmp_path / "Walker2d-v5")
    sizes = {name: (tmp_path / "Walker2d-v5" / name).stat().st_size for name in card.files}
    assert max(sizes.values()) < 2_000_000, sizes
    assert card.obs_dim == 17 and card.act_dim == 6


def test_unfinished_checkpoint_is_refused_unless_asked(tiny_run, tmp_path):
    state, manifest = load_checkpoint(tiny_run)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_bytes((tiny_run / "config.json").read_bytes())
    save_checkpoint(run, dataclasses.replace(state, finished=False, step=200), manifest)
    out = tmp_path / "models" / "m"
    proc = run_module("training.export", str(run), "--out", str(out))
    assert proc.returncode == 2 and "checkpoint is unfinished (step 200 of 400)" in proc.stderr
    assert not out.exists() and not out.parent.exists()
    ok = run_module("training.export", str(run), "--out", str(out), "--allow-unfinished")
    assert ok.returncode == 0 and not read_card(out).training.finished


def test_mismatched_config_is_refused(tiny_run, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run, *load_checkpoint(tiny_run))
    config = (tiny_run / "config.json").read_text().replace('"gamma": 0.99', '"gamma": 0.9')
    (run / "config.json").write_text(config)
    proc = run_module("training.export", str(run), "--out", str(tmp_path / "m"))
    assert proc.returncode == 2 and "another config" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("content", [None, b"not a checkpoint"])
def test_missing_or_corrupt_checkpoint_is_refused(tiny_run, tmp_path, content):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_bytes((tiny_run / "config.json").read_bytes())
    if content is not None:
        checkpoint_dir(run).mkdir()
        (checkpoint_dir(run) / MANIFEST_FILE).write_bytes(content)
    proc = run_module("training.export", str(run), "--out", str(tmp_path / "m"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert not (tmp_path / "m").exists()


def test_failed_export_keeps_the_existing_model(tiny_run, tiny_model, tmp_path):

    out = tmp_path / "m"
    shutil.copytree(tiny_model, out)
    before = (out / "model.json").read_text()
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_bytes((tiny_run / "config.json").read_bytes())
    proc = run_module("training.export", str(run), "--out", str(out))
    assert proc.returncode == 2 and (out / "model.json").read_text() == before


def test_an_out_that_is_not_a_model_folder_is_refused_and_left_whole(tiny_run, tiny_model, tmp_path):
    from training.export import main

    notes = tmp_path / "notes"  # a user's folder
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me")
    afile = tmp_path / "afile"
    afile.write_text("keep me too")
    run_files = sorted(p.name for p in tiny_run.iterdir())
    for out in (notes, afile, tiny_run):  # the run folder itself given as --out
        code, err = call_main(main, str(tiny_run), "--out", str(out))
        assert code == 2 and f"--out {out} exists and is not a model folder (no model.json)" in err, err
    assert (notes / "todo.txt").read_text() == "keep me" and afile.read_text() == "keep me too"
    assert sorted(p.name for p in tiny_run.iterdir()) == run_files
    assert not list(tmp_path.glob(".*tmp-*"))  # no temporary folder left behind
    model = tmp_path / "model"
    shutil.copytree(tiny_model, model)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main([str(tiny_run), "--out", str(model)]) == 0  # a model folder is replaced whole
    assert "replacing the model folder that was there" in out.getvalue()


def test_critic_with_its_own_sizes_exports_with_parity(tmp_path):
    from tests.conftest import TINY

    run = tmp_path / "run"
    run_module(
        "training.train",
        *TINY,
        "--steps",
        "250",
        "--critic-hidden-sizes",
        "16",
        "16",
        "16",
        "--out",
        str(run),
        check=True,
    )
    card = export_run(run, tmp_path / "m")  # export itself checks ONNX against PyTorch
    assert card.training.config["critic_hidden_sizes"] == [16, 16, 16]
    policy = OnnxPolicy(tmp_path / "m")
    assert policy.act(np.zeros((2, 2), np.float32), 1, 4).actions.shape == (2, 2)


def test_onnx_weights_load_back_into_torch(tiny_run, tiny_model):
    """load_onnx_weights is the inverse of export: the loaded networks give the run's outputs."""
    from training.algo.onnx_graphs import load_onnx_weights

    fields, critic = build_networks(load_config(tiny_run), load_checkpoint(tiny_run)[0])
    fresh, fresh_critic = build_networks(load_config(tiny_run), load_checkpoint(tiny_run)[0])
    actor, fresh_actor = fields.sde, fresh.sde
    torch.manual_seed(1)
    for p in [*fresh_actor.parameters(), *fresh_critic.parameters()]:
        torch.nn.init.normal_(p)
    load_onnx_weights(tiny_model / "actor.onnx", tiny_model / "critic.onnx", fresh_actor, fresh_critic)
    obs, u, t = torch.randn(5, actor.obs_dim), torch.randn(5, actor.act_dim), torch.rand(5, 1)
    with torch.no_grad():
        for a, b in zip(actor(obs, u, t), fresh_actor(obs, u, t)):
            assert torch.equal(a, b)
        assert torch.allclose(critic(obs, u), fresh_critic(obs, u), atol=0, rtol=0)


# A folder the previous format version wrote (separate prefix, K=4, L=1): its policy.onnx
# integrates on the grid i / steps, which the step rule follows only for steps 1 and K.
FORMAT_V1_FOLDER = REPO / "tests" / "data" / "format-v1" / "MultiGoal-v0"


def _deterministic_actions(policy: OnnxPolicy, steps: int) -> np.ndarray:
    rng = np.random.default_rng(steps)
    obs = rng.standard_normal((8, policy.card.obs_dim)).astype(np.float32)
    u0 = rng.standard_normal((8, 3, policy.card.act_dim)).astype(np.float32)
    return policy.act_with_noise(obs, u0, np.empty((0, 8, 3, policy.card.act_dim), np.float32), steps, True).actions


def test_a_version_1_folder_is_served_by_the_current_rule_and_upgrades_in_place(tmp_path):
    from training.export import main as export_main

    old = OnnxPolicy(FORMAT_V1_FOLDER)
    assert old.card.format_version == 1 and old.card.sampler.prefix_network == "separate"
    folder = tmp_path / FORMAT_V1_FOLDER.name
    shutil.copytree(FORMAT_V1_FOLDER, folder)
    assert call_main(export_main, "--upgrade", str(folder)) == (0, "")
    new = OnnxPolicy(folder)
    assert new.card.format_version == 2 and new.card.eval == old.card.eval
    for name in ("actor.onnx", "critic.onnx", "prefix_actor.onnx"):  # only the policy graph is rebuilt
        assert (folder / name).read_bytes() == (FORMAT_V1_FOLDER / name).read_bytes()
    assert (folder / "policy.onnx").read_bytes() != (FORMAT_V1_FOLDER / "policy.onnx").read_bytes()
    for steps in (1, 2, 3, 4, 8):
        # The old folder samples steps other than 1 and K step by step, the new one in its
        # rebuilt graph: the same actions either way.
        np.testing.assert_allclose(_deterministic_actions(old, steps), _deterministic_actions(new, steps), atol=1e-5)
    # The old graph itself follows the old grid at 2 steps: what the step-by-step path avoids.
    rng = np.random.default_rng(2)
    feed = {
        "obs": rng.standard_normal((8, old.card.obs_dim)).astype(np.float32),
        "noise": rng.standard_normal((8, 3, old.card.act_dim)).astype(np.float32),
        "steps": np.array(2, np.int64),
    }
    (old_graph_actions, _) = old.narrow.policy.run(None, feed)
    assert np.abs(old_graph_actions - new.narrow.policy.run(None, feed)[0]).max() > 1e-3
    card_bytes = (folder / "model.json").read_bytes()
    assert call_main(export_main, "--upgrade", str(folder)) == (0, "")  # already current: left as it is
    assert (folder / "model.json").read_bytes() == card_bytes


def test_upgrade_refuses_what_is_not_a_model_folder(tmp_path):
    from training.export import main as export_main

    code, err = call_main(export_main, "--upgrade", str(tmp_path))
    assert code == 2 and "model.json" in err
    code, err = call_main(export_main, "--upgrade", str(tmp_path), "--out", str(tmp_path / "x"))
    assert code == 2 and "--out" in err
