"""training.algo.numerics: subnormal floats flushed to zero in training and export."""

from __future__ import annotations

import torch


def test_flush_subnormals_zeroes_subnormal_results():
    from training.algo.numerics import flush_subnormals

    try:
        flush_subnormals(False)  # an ONNX Runtime session made earlier in this process may have set it
        tiny = torch.tensor([1e-39, 3e-42])  # subnormal in float32
        assert (tiny * 1.0 > 0).all()
        assert flush_subnormals(True)
        assert torch.equal(tiny * 1.0, torch.zeros(2))
    finally:
        flush_subnormals(False)
