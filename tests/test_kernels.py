"""The compiled Mish kernel (training.algo.kernels) against the eager definition, and its fallback."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from tests.conftest import REPO
from training.algo.kernels import compiled_kernels


def reference_mish(x: torch.Tensor) -> torch.Tensor:
    return x * torch.tanh(torch.nn.functional.softplus(x))


@pytest.fixture(scope="module")
def kernel():
    module = compiled_kernels()
    if module is None:
        pytest.skip("the Mish kernel cannot be built here (no C++ compiler or ninja)")
    return module


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 2e-6), (torch.bfloat16, 1.6e-2)])
def test_forward_and_backward_match_the_definition(kernel, dtype, tol):
    g = torch.Generator().manual_seed(0)
    # Ordinary values, large ones (mish(x) = x), very negative ones (underflow to 0) and 0.
    x = torch.cat([torch.randn(4096, generator=g) * 4, torch.tensor([30.0, 21.0, 0.0, -30.0, -120.0, -1e4])])
    grad = torch.randn(x.shape, generator=g)
    xr = x.clone().requires_grad_(True)
    reference_mish(xr).backward(grad)
    forward = kernel.mish_forward(x.to(dtype)).float()
    backward = kernel.mish_backward(x.to(dtype), grad.to(dtype)).float()
    # bf16 rounds the input too: compare with the definition at the rounded input.
    xq = x.to(dtype).float().requires_grad_(True)
    reference_mish(xq).backward(grad.to(dtype).float())
    assert torch.allclose(forward, reference_mish(xq.detach()), rtol=tol, atol=tol)
    assert torch.allclose(backward, xq.grad, rtol=tol, atol=tol)
    if dtype == torch.float32:
        assert torch.allclose(forward, reference_mish(x), rtol=tol, atol=tol)
        assert torch.allclose(backward, xr.grad, rtol=tol, atol=tol)
    assert torch.isfinite(forward).all() and torch.isfinite(backward).all()


def test_the_mish_of_the_networks_uses_it_and_autograd_agrees(kernel):
    from training.algo.networks import mish

    x = torch.randn(64, 32, dtype=torch.float64).float().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: mish(v.float()).double(), (x.double(),), eps=1e-3, atol=1e-3)
    y = mish(x)
    y.sum().backward()
    assert "MishFunction" in y.grad_fn.name()  # the kernel's C++ autograd node
    reference = x.detach().clone().requires_grad_(True)
    reference_mish(reference).sum().backward()
    assert torch.allclose(x.grad, reference.grad, rtol=2e-6, atol=2e-6)
    with torch.no_grad():
        assert mish(x).grad_fn is None  # no graph without gradients


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp64"])
def test_the_compiled_layer_stacks_equal_the_python_ones(kernel, monkeypatch, precision):
    # mlp_forward and twin_forward run the networks' own ops in C++: outputs and gradients
    # must be bit-equal to the Python loop's, detach included (no critic weight gradient).
    # Outputs are fp32, except a float64 copy's (the export's parity reference) stay fp64.
    import training.algo.networks as networks
    from training.algo.precision import Bf16Copy

    torch.manual_seed(0)
    actor, critic = networks.FlowActor(11, 3, (32, 32)), networks.TwinCritic(11, 3, (32, 32))
    dtype = torch.float64 if precision == "fp64" else torch.float32
    if precision == "bf16":
        actor, critic = Bf16Copy(actor), Bf16Copy(critic)
    actor, critic = (actor.double(), critic.double()) if precision == "fp64" else (actor, critic)
    obs, t = torch.randn(16, 11, dtype=dtype), torch.rand(16, 1, dtype=dtype)
    u = torch.randn(16, 3, dtype=dtype, requires_grad=True)

    def run():
        u.grad = None
        for p in [*actor.twin.parameters(), *critic.twin.parameters()] if precision == "bf16" else []:
            p.grad = None
        if precision != "bf16":
            actor.zero_grad(set_to_none=True)
            critic.zero_grad(set_to_none=True)
        velocity, log_sigma = actor(obs, u, t)
        q = critic(obs, velocity)
        q_const = critic(obs, torch.tanh(velocity), detach=True)
        (q.sum() + q_const.sum() + log_sigma.sum()).backward()
        nets = (actor.twin, critic.twin) if precision == "bf16" else (actor, critic)
        grads = [p.grad.clone() for net in nets for p in net.parameters()]
        return [velocity.detach(), log_sigma.detach(), q.detach(), q_const.detach(), u.grad.clone(), *grads]

    compiled = run()
    assert all(x.dtype == dtype for x in compiled[:4])
    # The Python loop, with the same compiled Mish between the layers.
    monkeypatch.setattr(networks, "compiled_kernels", lambda: None)
    monkeypatch.setattr(networks, "mish", kernel.mish_autograd)
    python = run()
    assert len(compiled) == len(python)
    for a, b in zip(compiled, python):
        assert torch.equal(a, b)


def test_without_the_kernels_one_line_says_so_and_the_networks_still_work():
    script = (
        "import torch; from training.algo.networks import FlowActor, TwinCritic, mish; x = torch.linspace(-5, 5, 11); "
        "v, s = FlowActor(4, 2, (8,))(torch.zeros(3, 4), torch.zeros(3, 2), 0.5); "
        "assert v.shape == s.shape == (3, 2) and TwinCritic(4, 2, (8,))(torch.zeros(3, 4), v).shape == (2, 3); "
        "print(float((mish(x) - x * torch.tanh(torch.nn.functional.softplus(x))).abs().max()))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script],
        cwd=REPO,
        env=os.environ | {"TRFP_NO_KERNELS": "1"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert float(proc.stdout) < 1e-5
    lines = [line for line in proc.stderr.splitlines() if "compiled kernels" in line]
    assert len(lines) == 1 and "TRFP_NO_KERNELS" in lines[0], proc.stderr


def test_a_lock_left_by_a_killed_build_does_not_hang_the_next_load(tmp_path, monkeypatch):
    # torch waits for its build lock file to go away; a build killed midway leaves it
    # behind. The loader clears it under its own OS lock, which no dead process holds.
    import torch.utils.cpp_extension as cpp_extension

    import training.algo.kernels as kernels

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    folder = kernels.build_directory("\n".join(p.read_text() for p in kernels.SOURCES))
    assert folder.parent == tmp_path and folder.name.startswith("trfp_kernels_")
    folder.mkdir()
    (folder / "lock").write_text("")  # what a killed build leaves
    seen = {}

    def fake_load_inline(name, **kwargs):
        seen["lock_left"] = (folder / "lock").exists()
        seen["build_directory"] = kwargs["build_directory"]
        return "built"

    monkeypatch.setattr(cpp_extension, "load_inline", fake_load_inline)
    monkeypatch.setattr(kernels, "_built", {})
    monkeypatch.setattr(kernels.shutil, "which", lambda _: "/usr/bin/c++")
    monkeypatch.delenv("TRFP_NO_KERNELS", raising=False)
    assert kernels.compiled_kernels() == "built"
    assert seen == {"lock_left": False, "build_directory": str(folder)}


def test_each_version_of_the_source_builds_in_its_own_folder():
    from training.algo.kernels import build_directory

    a, b = build_directory("a"), build_directory("b")
    assert a == build_directory("a") and a.parent == b.parent  # stable, side by side
    assert a.name.startswith("trfp_kernels_") and b.name.startswith("trfp_kernels_") and a.name != b.name


def test_each_environment_builds_in_its_own_folder(monkeypatch):
    # torch's build files carry the environment's include paths: a folder shared by two
    # virtual environments was rebuilt at every switch between them.
    from training.algo.kernels import build_directory

    here = build_directory("a")
    monkeypatch.setattr(sys, "prefix", "/some/other/venv")
    other = build_directory("a")
    assert other.parent == here.parent and other.name != here.name
