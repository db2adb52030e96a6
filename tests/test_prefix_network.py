"""The separate prefix network (v_ode apart from v_sde), the entropy ablation and the diagnostics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model_format import POLICY_FILE, SamplerSpec, read_card, transport_plan
from model_format.runtime import OnnxPolicy
from tests.conftest import REPO, SERVED_MODEL, TINY, run_module
from tests.test_export import _torch_candidates
from training.algo.agent import TRFPAgent, build_sampler
from training.algo.buffer import ReplayBuffer
from training.algo.diagnostics import MC_SAMPLES, action_log_densities, action_log_density_samples, diagnostics
from training.algo.flow import integrate, standard_normal_log_prob
from training.algo.networks import VelocityFields
from training.algo.onnx_graphs import policy_model
from training.export import build_networks, check_parity
from training.run.checkpoint import load_checkpoint
from training.run.config import TrainConfig
from training.run.metrics import read_metrics


def _agent(**overrides) -> TRFPAgent:
    config = TrainConfig(hidden_sizes=(16, 16), prefix_network="separate", **overrides)
    return TRFPAgent(config, 3, np.full(2, -2.0), np.full(2, 2.0), torch.device("cpu"))


def _buffer(n: int = 64) -> ReplayBuffer:
    buffer = ReplayBuffer(n, 3, 2, torch.device("cpu"))
    for _ in range(n):
        buffer.add(np.random.randn(3), np.random.rand(2), 1.0, np.random.randn(3), False)
    return buffer


def _perturb(module: torch.nn.Module) -> None:
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn_like(p))


def test_step_rule_assigns_prefix_steps_to_v_ode():
    spec = SamplerSpec(steps=4, tail=1, solver="heun", default_candidates=1)
    assert [s.prefix for s in transport_plan(4, spec, stochastic=True)] == [True, True, True, False]
    assert [s.prefix for s in transport_plan(4, spec, stochastic=False)] == [True, True, True, False]
    assert [s.prefix for s in transport_plan(1, spec, stochastic=False)] == [True]  # one-step: v_ode at t=0
    # Eight steps refine the prefix (seven Heun steps by v_ode); the tail stays v_sde's one
    # step at t = 0.75, the only time the RL loss trains it.
    for stochastic in (False, True):
        plan = transport_plan(8, spec, stochastic=stochastic)
        assert [s.prefix for s in plan] == [True] * 7 + [False]
        assert (plan[-1].t0, plan[-1].t1, plan[-1].noisy) == (0.75, 1.0, stochastic)
    # A stochastic one-step request would evaluate v_sde at t = 0, where nothing trains it.
    with pytest.raises(ValueError, match="stochastic request needs steps >= 2"):
        transport_plan(1, spec, stochastic=True)


@pytest.mark.parametrize("flow_steps", [1, 2, 4])
def test_an_all_tail_sampler_with_a_separate_prefix_exports_with_parity(flow_steps):
    # L = K leaves no prefix: every step is v_sde's, the one-step graph's included.
    config = TrainConfig(hidden_sizes=(16, 16), prefix_network="separate", flow_steps=flow_steps, tail_steps=flow_steps)
    card = read_card(SERVED_MODEL)  # MultiGoal-v0: 2-d observations and actions
    card = card.model_copy(update={"sampler": build_sampler(config)})
    low, high = np.array(card.action.low), np.array(card.action.high)
    agent = TRFPAgent(config, card.obs_dim, low, high, torch.device("cpu"))
    _perturb(agent.ode_actor)  # v_ode far from v_sde: a step given the wrong field shows
    blobs = {POLICY_FILE: policy_model(agent.fields, agent.critic, card, {}).SerializeToString()}
    assert check_parity(agent.fields, agent.critic, card, blobs).ok


def test_separate_prefix_needs_a_tail():
    with pytest.raises(ValueError, match="tail"):
        TrainConfig(prefix_network="separate", tail_steps=0).validate()
    with pytest.raises(ValueError, match="tail"):
        SamplerSpec(steps=4, tail=0, solver="heun", default_candidates=1, prefix_network="separate")


def test_separate_prefix_needs_straightening():
    # L_fm is v_ode's only loss: without it v_ode would stay at its random initial weights.
    for off in ({"straightening": False}, {"fm_weight": 0.0}):
        with pytest.raises(ValueError, match="--prefix-network separate needs flow straightening"):
            TrainConfig(prefix_network="separate", **off).validate()
        TrainConfig(prefix_network="shared", **off).validate()  # the shared ablation stays


def test_prefix_and_one_step_depend_on_v_ode_only():
    agent = _agent()
    obs, u0 = torch.randn(8, 3), torch.randn(8, 2)
    with torch.no_grad():
        u_cut = integrate(agent.fields, obs, u0, agent.prefix_plan)  # Heun's corrector at 0.75 included
        one = integrate(agent.fields, obs, u0, transport_plan(1, agent.sampler, False))
        standard = integrate(agent.fields, obs, u0, transport_plan(4, agent.sampler, False))
        _perturb(agent.actor)  # v_sde
        torch.testing.assert_close(integrate(agent.fields, obs, u0, agent.prefix_plan), u_cut, rtol=0, atol=0)
        torch.testing.assert_close(integrate(agent.fields, obs, u0, transport_plan(1, agent.sampler, False)), one)
        assert not torch.allclose(integrate(agent.fields, obs, u0, transport_plan(4, agent.sampler, False)), standard)
        _perturb(agent.ode_actor)
        assert not torch.allclose(integrate(agent.fields, obs, u0, agent.prefix_plan), u_cut)


def test_rl_loss_trains_v_sde_only_and_straightening_v_ode_only():
    agent = _agent()
    obs, u0 = torch.randn(16, 3), torch.randn(16, 2)
    with torch.no_grad():
        u_cut = integrate(agent.fields, obs, u0, agent.prefix_plan)
    torch.manual_seed(5)
    (rl_loss, _), (fm_loss, _), _ = agent.actor_loss_terms(obs, u0, u_cut)
    rl_grads = torch.autograd.grad(rl_loss, list(agent.ode_actor.parameters()), allow_unused=True)
    assert all(g is None for g in rl_grads)  # no RL signal reaches v_ode (Sec. 4.3)
    fm_grads = torch.autograd.grad(fm_loss, list(agent.actor.parameters()), allow_unused=True)
    assert all(g is None for g in fm_grads)  # straightening does not touch v_sde


def test_update_moves_both_networks_and_each_has_its_own_adam_state():
    agent = _agent(batch_size=16)
    before_ode = [p.clone() for p in agent.ode_actor.parameters()]
    before_sde = [p.clone() for p in agent.actor.parameters()]
    metrics = agent.update(_buffer().sample(16))
    assert all(not torch.equal(a, b) for a, b in zip(before_ode, agent.ode_actor.parameters()))
    assert all(not torch.equal(a, b) for a, b in zip(before_sde, agent.actor.parameters()))
    assert set(agent.ode_opt.state) and not set(agent.ode_opt.state) & set(agent.actor_opt.state)
    assert all(torch.isfinite(v) for v in metrics.values())


def test_without_straightening_v_ode_stays_put():
    # Why TrainConfig.validate refuses separate without straightening (the agent itself does not).
    agent = _agent(batch_size=16, straightening=False)
    before = [p.clone() for p in agent.ode_actor.parameters()]
    agent.update(_buffer().sample(16))
    assert all(torch.equal(a, b) for a, b in zip(before, agent.ode_actor.parameters()))


def test_state_dict_round_trip_keeps_v_ode():
    agent, other = _agent(batch_size=16), _agent(batch_size=16)
    agent.update(_buffer().sample(16))
    other.load_state_dict(agent.state_dict())
    for a, b in zip(agent.ode_actor.parameters(), other.ode_actor.parameters()):
        assert torch.equal(a, b)
    assert other.ode_opt.state_dict()["state"].keys() == agent.ode_opt.state_dict()["state"].keys()


@pytest.mark.parametrize("prefix_network", ["shared", "separate"])
def test_surrogate_without_u0_drops_exactly_log_n_u0(prefix_network):
    config = dict(hidden_sizes=(16, 16), prefix_network=prefix_network)
    a = TRFPAgent(TrainConfig(**config, surrogate_u0=True), 3, np.full(2, -2.0), np.full(2, 2.0), torch.device("cpu"))
    b = TRFPAgent(TrainConfig(**config, surrogate_u0=False), 3, np.full(2, -2.0), np.full(2, 2.0), torch.device("cpu"))
    b.load_state_dict(a.state_dict())
    obs, u0 = torch.randn(8, 3), torch.randn(8, 2)
    with torch.no_grad():
        u_cut = integrate(a.fields, obs, u0, a.prefix_plan)
        torch.manual_seed(2)
        _, log_prob_a, _, _ = a._sample(obs, u_cut, u0)
        torch.manual_seed(2)
        _, log_prob_b, _, _ = b._sample(obs, u_cut, u0)
    torch.testing.assert_close(log_prob_a - log_prob_b, standard_normal_log_prob(u0))


def test_mc_log_density_matches_the_known_density_of_a_zero_field():
    # Zero networks: the field is 0 and log-sigma is -1.5 everywhere, so u_K = u0 + sigma eps
    # ~ N(0, (1 + sigma^2) I) (what the Monte Carlo mixture must find), while the surrogate
    # without log N(u0) is the conditional log N(u_K; u0, sigma^2 I).
    from training.algo.flow import squash_log_det

    agent = _agent(surrogate_u0=False)
    with torch.no_grad():
        for p in [*agent.actor.parameters(), *agent.ode_actor.parameters()]:
            p.zero_()
    torch.manual_seed(0)
    surrogate, mc = action_log_densities(agent, torch.randn(8, 3))
    sigma = math.exp(-1.5)  # -5 + 0.5 * 7 * (tanh(0) + 1)
    width = math.sqrt(1 + sigma**2)
    u = torch.randn(400_000, 2) * width
    log_det = squash_log_det(u, agent.action_scale)
    true_density = float((standard_normal_log_prob(u / width) - 2 * math.log(width) - log_det).mean())
    conditional = float((standard_normal_log_prob(torch.randn(400_000, 2)) - 2 * math.log(sigma) - log_det).mean())
    assert mc == pytest.approx(true_density, abs=0.15)
    assert surrogate == pytest.approx(conditional, abs=0.15)


def test_diagnostics_of_both_kinds():
    shared = TRFPAgent(TrainConfig(hidden_sizes=(16, 16)), 3, np.full(2, -2.0), np.full(2, 2.0), torch.device("cpu"))
    batch = _buffer().sample(32)
    out = diagnostics(shared, batch)
    assert out["diag/rl_fm_grad_ratio"] > 0 and -1 <= out["diag/rl_fm_grad_cosine"] <= 1
    assert out["diag/residual_t0"] >= 0 and out["diag/residual_prefix_end"] >= 0 and out["diag/one_step_gap"] >= 0
    assert all(math.isfinite(v) for v in out.values())
    separate = diagnostics(_agent(), batch)
    assert "diag/rl_fm_grad_ratio" not in separate and math.isfinite(separate["diag/mc_log_prob"])


def test_separate_run_logs_diagnostics_and_exports_a_prefix_graph(separate_run):
    run, model = separate_run
    rows = read_metrics(run)
    for key in ("residual_t0", "residual_prefix_end", "one_step_gap", "surrogate_log_prob", "mc_log_prob"):
        assert math.isfinite(float(rows[-1][f"diag/{key}"])), key
    assert "diag/rl_fm_grad_ratio" not in rows[-1]  # shared-mode diagnostic only
    assert "ode_actor" in load_checkpoint(run)[0].agent
    card = read_card(model)
    assert card.sampler.prefix_network == "separate" and "prefix_actor.onnx" in card.files


def test_log_density_samples_average_to_the_logged_diagnostics():
    agent, obs = _agent(), torch.randn(8, 3)
    torch.manual_seed(3)
    surrogate, mc = action_log_density_samples(agent, obs)
    torch.manual_seed(3)
    assert (float(surrogate.mean()), float(mc.mean())) == action_log_densities(agent, obs)
    assert surrogate.shape == mc.shape == (8 * MC_SAMPLES,)


@pytest.mark.parametrize(
    "steps,deterministic", [(1, True), (2, True), (3, True), (4, True), (8, True), (2, False), (4, False), (8, False)]
)
def test_separate_model_serves_what_pytorch_samples(separate_run, steps, deterministic):
    run, model = separate_run
    from training.run.checkpoint import load_config

    fields, critic = build_networks(load_config(run), load_checkpoint(run)[0])
    policy = OnnxPolicy(model)
    with pytest.raises(ValueError, match="stochastic request needs steps >= 2"):
        policy.act(np.zeros((1, policy.card.obs_dim), np.float32), 1, 3, deterministic=False)
    rng = np.random.default_rng(steps)
    obs = rng.standard_normal((6, policy.card.obs_dim)).astype(np.float32)
    u0, eps = policy.noise(6, steps, 3, deterministic, seed=11)
    served = policy.act_with_noise(obs, u0, eps, steps, deterministic)
    plan = transport_plan(steps, policy.card.sampler, stochastic=not deterministic)
    actions, scores = _torch_candidates(fields, critic, policy, obs, u0, plan, None if deterministic else eps)
    best = scores.argmax(axis=1)
    np.testing.assert_allclose(served.actions, actions[np.arange(6), best], atol=2e-5)


def test_shipped_shared_models_still_read_as_shared():
    for name in ("Hopper-v5", "Walker2d-v5", "InvertedPendulum-v5"):  # format 1 cards without the field
        card = read_card(REPO / "models" / name)
        assert card.sampler.prefix_network == "shared" and "prefix_actor.onnx" not in card.files
        assert OnnxPolicy(REPO / "models" / name).narrow.prefix_actor is None
    identity = torch.nn.Identity()
    assert not VelocityFields.of(identity).separate and VelocityFields.of(VelocityFields.of(identity)).ode is identity


def test_cli_refuses_a_separate_prefix_without_a_tail(tmp_path):
    proc = run_module(
        "training.train", *TINY, "--prefix-network", "separate", "--tail-steps", "0", "--out", str(tmp_path / "r")
    )
    assert proc.returncode == 2 and "--prefix-network separate needs a stochastic tail" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "r").exists()
