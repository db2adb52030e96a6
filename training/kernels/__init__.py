"""Small compiled kernels for the update (Mish, fp32 and bf16), built on first use with torch's C++
extension loader (needs a C++ compiler and ninja; built once per machine and cached).

Where the build cannot happen, one line says so on stderr and Mish runs in eager PyTorch
(correct, slower): nothing else depends on the kernels. ``TRFP_NO_KERNELS=1`` skips them.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from types import ModuleType

SOURCE = Path(__file__).resolve().parent / "mish.cpp"
_built: dict[str, ModuleType | None] = {}


def compiled_mish() -> ModuleType | None:
    """The compiled Mish (``mish_forward(x)``, ``mish_backward(x, grad)``, fp32 or bf16
    CPU tensors), or None where it cannot be built."""
    if "mish" in _built:
        return _built["mish"]
    module = None
    compiler = os.environ.get("CXX", "c++")
    if os.environ.get("TRFP_NO_KERNELS"):
        reason = "TRFP_NO_KERNELS is set"
    elif shutil.which(compiler) is None:
        reason = f"no C++ compiler ({compiler}) on PATH"
    else:
        reason = None
        try:
            from torch.utils.cpp_extension import load_inline

            module = load_inline(
                "trfp_mish",
                cpp_sources=[SOURCE.read_text()],
                functions=["mish_forward", "mish_backward"],
                extra_cflags=["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp"],
                extra_ldflags=["-fopenmp"],
            )
        except Exception as exc:  # a missing ninja, a failed build: fall back, do not stop the run
            reason = f"{type(exc).__name__}: {str(exc).splitlines()[0][:160] if str(exc) else ''}"
    if module is None:
        print(f"trfp: the Mish kernel is not built ({reason}); Mish runs in eager PyTorch", file=sys.stderr)
    _built["mish"] = module
    return module
