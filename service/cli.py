"""``trfp-serve``: the policy service under uvicorn, as ``uvicorn service.app:app`` runs it.

    trfp-serve [--host 127.0.0.1] [--port 8000] [--timeout-keep-alive 5] [--limit-concurrency N]

Everything else is a ``TRFP_*`` environment variable (``service.settings``). The serving
install has no torch, and nothing here imports the trainer.
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    """The command line: where to listen and uvicorn's connection limits."""
    p = argparse.ArgumentParser(
        prog="trfp-serve",
        description="Serve the model folders of TRFP_MODEL_DIR (default: the shipped models/) over HTTP "
        "(and gRPC with TRFP_GRPC_PORT). Settings are TRFP_* environment variables.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port")
    p.add_argument("--timeout-keep-alive", type=int, default=5, help="seconds an idle keep-alive connection stays open")
    p.add_argument("--limit-concurrency", type=int, default=None, help="most connections at once (503 past it)")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    p.add_argument("--no-access-log", action="store_true", help="drop uvicorn's own access log (TRFP_ACCESS_LOG stays)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run uvicorn on ``service.app:app`` until it is stopped."""
    args = build_parser().parse_args(argv)
    import uvicorn

    uvicorn.run(
        "service.app:app",
        host=args.host,
        port=args.port,
        timeout_keep_alive=args.timeout_keep_alive,
        limit_concurrency=args.limit_concurrency,
        log_level=args.log_level,
        access_log=not args.no_access_log,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
