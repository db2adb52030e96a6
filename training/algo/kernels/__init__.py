"""Small compiled kernels for the update, built on first use with torch's C++ extension
loader (needs a C++ compiler and ninja; built once per machine and cached): Mish forward
and backward for fp32 and bf16 (``mish.cpp``), and the networks' layer stacks as one call
each (``layers.cpp``).

Where the build cannot happen, one line says so on stderr and the networks run in eager
PyTorch (correct, slower): nothing else depends on the kernels. ``TRFP_NO_KERNELS=1``
skips them.

Each version of the source builds in its own folder (named by its hash) under torch's
extension cache (``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``), so two
checkouts with different kernels do not rebuild each other's. A build killed midway (Ctrl-C,
SIGKILL) leaves torch's ``lock`` file behind, on which every later load would wait forever;
builds here take an OS file lock first (released when its process dies, however it dies),
so a ``lock`` file found while holding it is stale and is removed.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

# One extension from these sources, in this order (layers.cpp calls mish.cpp's mish_autograd).
SOURCES = tuple(Path(__file__).resolve().parent / name for name in ("mish.cpp", "layers.cpp"))
FUNCTIONS = ["mish_forward", "mish_backward", "mish_autograd", "mlp_forward", "twin_forward"]
CFLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp"]
_built: dict[str, ModuleType | None] = {}


def build_directory(source: str) -> Path:
    """Where this version of the kernel source is built (its flags, Python, torch and the
    environment too: torch's build files name the environment's include paths, so two
    virtual environments sharing one folder rebuilt it in turn, ~30 s at every switch)."""
    import torch

    build = [source, *CFLAGS, sys.version.split()[0], torch.__version__, sys.prefix]
    digest = hashlib.sha256("\n".join(build).encode()).hexdigest()[:16]
    root = Path(os.environ.get("TORCH_EXTENSIONS_DIR") or Path.home() / ".cache" / "torch_extensions")
    return root / f"trfp_kernels_{digest}"


@contextlib.contextmanager
def exclusive_build(folder: Path) -> Iterator[None]:
    """Hold an OS lock on ``folder``'s build, and clear torch's lock file if a dead build
    left one (no live build can hold it while this lock is ours)."""
    folder.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX: torch's own lock only
        yield
        return
    with open(folder.with_name(folder.name + ".flock"), "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        (folder / "lock").unlink(missing_ok=True)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def compiled_kernels() -> ModuleType | None:
    """The compiled kernels, or None where they cannot be built: ``mish_forward(x)``,
    ``mish_backward(x, grad)`` and ``mish_autograd(x)`` (the two as a C++ autograd
    function; fp32, bf16 or fp64 CPU tensors), ``mlp_forward(x, weights, biases)`` and
    ``twin_forward(x, weights, biases, detach)`` (``training.algo.networks``' layer stacks)."""
    if "kernels" in _built:
        return _built["kernels"]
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

            source = "\n".join(path.read_text() for path in SOURCES)
            folder = build_directory(source)
            with exclusive_build(folder):
                module = load_inline(
                    "trfp_kernels",
                    cpp_sources=[source],
                    functions=FUNCTIONS,
                    extra_cflags=CFLAGS,
                    extra_ldflags=["-fopenmp"],
                    build_directory=str(folder),
                )
        except Exception as exc:  # a missing ninja, a failed build: fall back, do not stop the run
            reason = f"{type(exc).__name__}: {str(exc).splitlines()[0][:160] if str(exc) else ''}"
    if module is None:
        message = f"trfp: the compiled kernels are not built ({reason}); Mish and the networks run in eager PyTorch"
        print(message, file=sys.stderr)
    _built["kernels"] = module
    return module
