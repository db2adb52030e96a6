"""The trfp version, read once from the installed package's metadata (pyproject.toml).

The service (OpenAPI document, OIP server metadata over HTTP and gRPC) and the clients
import it from here, so the version is written in one place only.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version


def installed_version() -> str:
    """The version of the installed ``trfp`` distribution; ``0+unknown`` for a source tree
    that was never installed (``pip install -e .`` records it)."""
    try:
        return version("trfp")
    except PackageNotFoundError:
        return "0+unknown"


VERSION = installed_version()
