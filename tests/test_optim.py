"""training.algo.optim: the direct fused-Adam call is torch's own step, bit for bit."""

from __future__ import annotations

import torch
from torch import nn

from training.algo.optim import adam, adam_step


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(7, 16), nn.Tanh(), nn.Linear(16, 3))


def _train(net: nn.Module, optimizer: torch.optim.Optimizer, step, updates: int = 5) -> None:
    generator = torch.Generator().manual_seed(1)
    for _ in range(updates):
        x = torch.randn(32, 7, generator=generator)
        optimizer.zero_grad(set_to_none=True)
        net(x).pow(2).mean().backward()
        step(optimizer)


def test_adam_step_matches_torch_step_bitwise():
    ours, theirs = _net(), _net()
    ours_opt, theirs_opt = adam(ours.parameters(), 1e-2), adam(theirs.parameters(), 1e-2)
    _train(ours, ours_opt, adam_step)
    _train(theirs, theirs_opt, lambda opt: opt.step())
    for a, b in zip(ours.parameters(), theirs.parameters()):
        assert torch.equal(a, b)
    ours_state, theirs_state = ours_opt.state_dict()["state"], theirs_opt.state_dict()["state"]
    for key in theirs_state:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(ours_state[key][name], theirs_state[key][name]), (key, name)


def test_adam_step_moves_the_weights_after_the_first_step():
    # The first step creates the state through torch; later ones are direct calls that
    # must still move the weights and count the steps.
    net = _net()
    optimizer = adam(net.parameters(), 1e-2)
    _train(net, optimizer, adam_step, updates=1)
    before = [p.detach().clone() for p in net.parameters()]
    _train(net, optimizer, adam_step, updates=2)
    assert all(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
    assert all(float(s["step"]) == 3.0 for s in optimizer.state.values())


def test_parameters_without_gradient_are_left_alone():
    net = _net()
    optimizer = adam(net.parameters(), 1e-2)
    _train(net, optimizer, adam_step, updates=2)
    frozen = net[2].weight
    kept, state_step = frozen.detach().clone(), float(optimizer.state[frozen]["step"])
    optimizer.zero_grad(set_to_none=True)
    net(torch.randn(4, 7)).sum().backward()
    frozen.grad = None
    adam_step(optimizer)
    assert torch.equal(frozen, kept) and float(optimizer.state[frozen]["step"]) == state_step


def test_other_optimizers_and_hooks_go_through_torch():
    # A non-fused Adam and a fused one with a step hook both take optimizer.step().
    for fused, hook in ((False, False), (True, True)):
        net, reference = _net(), _net()
        optimizer = torch.optim.Adam(net.parameters(), lr=1e-2, fused=fused or None, foreach=False)
        calls: list[int] = []
        if hook:
            optimizer.register_step_post_hook(lambda *_, calls=calls: calls.append(1))
        _train(net, optimizer, adam_step)
        assert len(calls) == (5 if hook else 0)
        reference_opt = torch.optim.Adam(reference.parameters(), lr=1e-2, fused=fused or None, foreach=False)
        _train(reference, reference_opt, lambda opt: opt.step())
        for a, b in zip(net.parameters(), reference.parameters()):
            assert torch.equal(a, b)
