"""The seed -> noise rule (docs/model-format.md): SplitMix64 per row, Box-Muller's cosine
branch, the batch layout, and its JavaScript reference giving the service's actions."""

from __future__ import annotations

import json
import shutil
import subprocess

import httpx
import numpy as np
import pytest

from model_format.runtime import draw_noise, splitmix64, standard_normals
from tests.conftest import REPO

EXAMPLE = REPO / "clients/examples/onnx"
MASK = 2**64 - 1


def splitmix64_scalar(seed: int, count: int) -> list[int]:
    """Vigna's splitmix64.c, one output at a time, in Python integers."""
    out, state = [], seed
    for _ in range(count):
        state = (state + 0x9E3779B97F4A7C15) & MASK
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        out.append(z ^ (z >> 31))
    return out


def test_splitmix64_is_the_reference_generator():
    seeds = [0, 1, 1234567, 2**63 - 1, MASK]
    words = splitmix64(np.array(seeds, np.uint64), 5)
    assert [[int(w) for w in row] for row in words] == [splitmix64_scalar(s, 5) for s in seeds]
    assert int(words[2, 0]) == 6457827717110365317  # splitmix64.c's first output from 1234567


def test_standard_normals_edges_and_moments():
    # hi = 0 -> u1 = 2**-32 (the largest radius), lo = 0 -> cos(0) = 1; hi = 2**32 - 1 -> u1 = 1 -> 0
    edges = standard_normals(np.array([0, 0xFFFFFFFF_00000000, 0x00000000_40000000], np.uint64))
    assert edges[0] == np.float32(np.sqrt(64 * np.log(2))) and edges[1] == 0
    assert abs(edges[2]) < 1e-6  # u2 = 1/4: cos(pi / 2)
    z = standard_normals(splitmix64(np.arange(100, dtype=np.uint64), 2000)).astype(np.float64).ravel()
    assert z.dtype == np.float64 and z.size == 200_000
    assert abs(z.mean()) < 0.01 and abs(z.var() - 1) < 0.01
    assert abs(np.mean(np.abs(z) < 1) - 0.6827) < 0.005 and abs(np.mean(np.abs(z) < 2) - 0.9545) < 0.003
    rows = z.reshape(100, 2000)
    assert abs(np.corrcoef(rows[:-1].ravel(), rows[1:].ravel())[0, 1]) < 0.01  # seed s against s + 1


def test_batch_layout_rows_are_seeds_plus_i():
    u0, eps = draw_noise(2**64 - 2, 3, 4, 2, 3)  # the row seeds wrap: 2**64 - 2, 2**64 - 1, 0
    assert u0.shape == (3, 4, 2) and eps.shape == (3, 3, 4, 2) and u0.dtype == eps.dtype == np.float32
    for i, row_seed in enumerate([2**64 - 2, 2**64 - 1, 0]):
        one_u0, one_eps = draw_noise(row_seed, 1, 4, 2, 3)
        assert np.array_equal(u0[i], one_u0[0]) and np.array_equal(eps[:, i], one_eps[:, 0])
        numbers = standard_normals(np.array(splitmix64_scalar(row_seed, 4 * 2 * 4), np.uint64))
        assert np.array_equal(u0[i].ravel(), numbers[:8])  # u0 first, (candidate, dim) order
        assert np.array_equal(eps[:, i].ravel(), numbers[8:])  # then (step, candidate, dim)
    no_tail_u0, no_eps = draw_noise(2**64 - 2, 3, 4, 2, 0)
    assert np.array_equal(no_tail_u0, u0) and no_eps.shape == (0, 3, 4, 2)  # deterministic: same u0


def test_unseeded_requests_draw_fresh_noise():
    first, second = draw_noise(None, 2, 4, 3, 1), draw_noise(None, 2, 4, 3, 1)
    assert first[0].shape == (2, 4, 3) and first[1].shape == (1, 2, 4, 3)
    assert not np.array_equal(first[0], second[0])
    assert draw_noise(None, 0, 4, 3, 0)[0].shape == (0, 4, 3)


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
@pytest.mark.parametrize("seed", [0, 7, 2**63 - 1, MASK])
def test_javascript_reference_draws_the_same_numbers(seed):
    proc = subprocess.run(
        ["node", str(EXAMPLE / "noise.mjs"), str(seed), "3", "4", "6", "2"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    drawn = json.loads(proc.stdout)
    u0, eps = draw_noise(seed, 3, 4, 6, 2)
    # float32 values printed as the shortest double that rounds back: equal bit for bit
    assert np.array_equal(np.array(drawn["u0"], np.float32), u0.ravel())
    assert np.array_equal(np.array(drawn["eps"], np.float32), eps.ravel())


@pytest.fixture(scope="module")
def onnxruntime_node():
    """The example's node_modules (``npm ci``); skips where npm or its registry is missing."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed")
    if not (EXAMPLE / "node_modules" / "onnxruntime-node").is_dir():
        install = subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=EXAMPLE, capture_output=True,
                                 text=True, timeout=600)  # fmt: skip
        if install.returncode != 0:
            pytest.skip(f"npm ci failed (no registry?): {install.stderr.strip()[-300:]}")
    return EXAMPLE


@pytest.mark.parametrize("steps", [1, 4])
def test_onnxruntime_node_gives_the_services_actions(onnxruntime_node, live_server, model_dir, steps):
    observations = [[0.5, -0.5], [-2.0, 1.5], [0.0, 0.0]]
    seed = 2**63 - 2  # the batch's last row seed passes 2**63: JavaScript must not lose bits
    body = {"model": "MultiGoal-v0", "observations": observations, "steps": steps, "candidates": 4, "seed": seed}
    served = httpx.post(f"{live_server}/act", json=body, timeout=30)
    assert served.status_code == 200, served.text
    proc = subprocess.run(
        ["node", str(onnxruntime_node / "act.mjs"), str(model_dir / "MultiGoal-v0"), json.dumps(observations),
         str(seed), str(steps), "4"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    local = json.loads(proc.stdout)
    np.testing.assert_allclose(local["actions"], served.json()["actions"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(local["q_values"], served.json()["q_values"], rtol=1e-6, atol=1e-5)
