"""Service latency and throughput against a bare FastAPI echo, side by side.

    python -m tools.serve_bench [--model NAME] [--requests 400] [--seconds 5] [--json]

Starts, on 127.0.0.1, the real service (``uvicorn service.app:app``) and a bare FastAPI
app whose one endpoint only parses and echoes a payload of the same shape
(``uvicorn tools.serve_bench:echo_app``), and the service with batching off; drives all
three with the same keep-alive httpx client, and reports p50/p99 latency and throughput
at concurrency 1 and 16 for ``/act`` with (K=1, N=4), (K=4, N=4), 8 observations at
(K=4, N=4) (where batching merges calls) and a batch of 256 observations at (K=1, N=4),
the K=1 and batch cases also in the raw float32 encoding (``/act/raw``, against the same
JSON echo), plus ONNX Runtime's own compute time for the same calls, measured in process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from fastapi import FastAPI
from pydantic import BaseModel

from service.settings import SHIPPED_MODELS

# ---- the bare echo app: parse a payload shaped like /act's, answer one shaped like its reply.

echo_app = FastAPI()


class EchoRequest(BaseModel):
    """Same fields as ``/act``'s request."""

    observation: list[float] | None = None
    observations: list[list[float]] | None = None
    model: str | None = None
    steps: int | None = None
    candidates: int | None = None
    deterministic: bool = True
    seed: int | None = None


class EchoResponse(BaseModel):
    """Same fields as ``/act``'s reply."""

    model: str
    steps: int
    candidates: int
    deterministic: bool
    nfe: int
    action: list[float] | None = None
    q_value: float | None = None
    actions: list[list[float]] | None = None
    q_values: list[float] | None = None


ECHO_ACT_DIM = int(os.environ.get("TRFP_ECHO_ACT_DIM", "6"))


@echo_app.post("/act", response_model=EchoResponse, response_model_exclude_none=True)
async def echo(body: EchoRequest) -> EchoResponse:
    """Echo: actions are the first act_dim observation values (async: no thread-pool hop,
    the fastest a FastAPI endpoint answers)."""
    common = dict(
        model=body.model or "echo", steps=body.steps or 1, candidates=body.candidates or 1, deterministic=True
    )
    if body.observation is not None:
        return EchoResponse(**common, nfe=0, action=body.observation[:ECHO_ACT_DIM], q_value=0.0)
    rows = body.observations or []
    return EchoResponse(**common, nfe=0, actions=[r[:ECHO_ACT_DIM] for r in rows], q_values=[0.0] * len(rows))


# ---- running servers and clients


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A uvicorn process on 127.0.0.1 for the duration of a ``with`` block."""

    def __init__(self, app: str, env: dict[str, str]):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(self.port), "--no-access-log"]
        cmd += ["--log-level", "warning"]
        self.proc = subprocess.Popen(cmd, env=os.environ | env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def __enter__(self) -> Server:
        import httpx

        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                httpx.get(self.url + "/docs", timeout=1)
                return self
            except httpx.TransportError:
                time.sleep(0.2)
        self.proc.kill()
        raise RuntimeError(f"server did not start: {self.url}")

    def __exit__(self, *_exc) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)


def encode(body: dict, raw: bool) -> tuple[str, dict, bytes, dict]:
    """Path, query, body bytes and headers of one request: JSON on ``/act``, or float32
    on ``/act/raw`` (options in the query)."""
    if not raw:
        return "/act", {}, json.dumps(body).encode(), {"content-type": "application/json"}
    rows = np.asarray(body.get("observations") or [body["observation"]], np.float32)
    params = {k: v for k, v in body.items() if k not in ("observation", "observations")}
    return "/act/raw", params, rows.astype("<f4").tobytes(), {"content-type": "application/octet-stream"}


def sequential(url: str, body: dict, requests: int, raw: bool = False) -> dict:
    """Concurrency 1: one keep-alive connection, one request after another."""
    import httpx

    path, params, payload, headers = encode(body, raw)
    latencies = []
    with httpx.Client(base_url=url, timeout=30, params=params) as client:
        for _ in range(20):  # warm up
            client.post(path, content=payload, headers=headers).raise_for_status()
        started = time.perf_counter()
        for _ in range(requests):
            t = time.perf_counter()
            client.post(path, content=payload, headers=headers).raise_for_status()
            latencies.append(time.perf_counter() - t)
        wall = time.perf_counter() - started
    return _summary(latencies, wall)


async def _concurrent(url: str, body: dict, clients: int, seconds: float, raw: bool) -> dict:
    import httpx

    path, params, payload, headers = encode(body, raw)
    latencies: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=limits, params=params) as client:
        stop = time.perf_counter() + seconds

        async def worker():
            nonlocal errors
            while time.perf_counter() < stop:
                t = time.perf_counter()
                try:
                    r = await client.post(path, content=payload, headers=headers)
                    errors += r.status_code != 200
                except httpx.HTTPError:
                    errors += 1
                latencies.append(time.perf_counter() - t)

        started = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(clients)))
        wall = time.perf_counter() - started
    return _summary(latencies, wall) | {"errors": errors}


def concurrent(url: str, body: dict, clients: int, seconds: float, raw: bool = False) -> dict:
    """``clients`` keep-alive connections sending as fast as answers come, for ``seconds``."""
    return asyncio.run(_concurrent(url, body, clients, seconds, raw))


def _summary(latencies: list[float], wall: float) -> dict:
    ms = np.array(latencies) * 1e3
    return {
        "requests": int(ms.size),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "requests_per_s": ms.size / wall,
    }


def ort_compute_ms(model_dir: Path, model: str, body: dict, repeats: int = 200) -> float:
    """ONNX Runtime's own time per call for the same request, in process."""
    from model_format.runtime import OnnxPolicy
    from service.settings import Settings

    defaults = Settings.model_fields
    policy = OnnxPolicy(model_dir / model, defaults["ort_threads"].default, defaults["ort_wide_threads"].default)
    rows = body.get("observations") or [body["observation"]]
    obs = np.asarray(rows, np.float32)
    for _ in range(10):
        policy.act(obs, body["steps"], body["candidates"])
    started = time.perf_counter()
    for _ in range(repeats):
        policy.act(obs, body["steps"], body["candidates"])
    return (time.perf_counter() - started) / repeats * 1e3


def main(argv: list[str] | None = None) -> int:
    """Run every case against both servers and print the comparison."""
    p = argparse.ArgumentParser(prog="python -m tools.serve_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", type=Path, default=SHIPPED_MODELS)
    p.add_argument("--model", default=None, help="model to drive (default: Walker2d-v5 if shipped, else the largest)")
    p.add_argument("--requests", type=int, default=400, help="requests per case at concurrency 1")
    p.add_argument("--seconds", type=float, default=5.0, help="duration of each concurrency-16 case")
    p.add_argument(
        "--load", type=float, default=0.0, metavar="SECONDS", help="only a load test of --clients for SECONDS"
    )
    p.add_argument("--clients", type=int, default=32, help="concurrent clients of the load test")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    from model_format import read_card

    cards = {d.name: read_card(d) for d in sorted(args.model_dir.iterdir()) if (d / "model.json").exists()}
    model = args.model or ("Walker2d-v5" if "Walker2d-v5" in cards else max(cards, key=lambda n: cards[n].obs_dim))
    card = cards[model]
    rng = np.random.default_rng(0)
    obs = rng.standard_normal(card.obs_dim).round(4).tolist()
    batch = rng.standard_normal((256, card.obs_dim)).round(4).tolist()
    # name: (body, raw). Raw cases send float32 to /act/raw; the echo always parses JSON.
    cases = {
        "act K=1 N=4": ({"model": model, "observation": obs, "steps": 1, "candidates": 4}, False),
        "act K=1 N=4 raw": ({"model": model, "observation": obs, "steps": 1, "candidates": 4}, True),
        "act K=4 N=4": ({"model": model, "observation": obs, "steps": 4, "candidates": 4}, False),
        "8 obs K=4 N=4": ({"model": model, "observations": batch[:8], "steps": 4, "candidates": 4}, False),
        "batch 256 K=1 N=4": ({"model": model, "observations": batch, "steps": 1, "candidates": 4}, False),
        "batch 256 K=1 N=4 raw": ({"model": model, "observations": batch, "steps": 1, "candidates": 4}, True),
    }
    env = {"TRFP_MODEL_DIR": str(args.model_dir), "TRFP_ACCESS_LOG": "false", "TRFP_ECHO_ACT_DIM": str(card.act_dim)}
    if args.load > 0:
        with Server("service.app:app", env) as service:
            result = concurrent(service.url, cases["act K=1 N=4"][0], args.clients, args.load)
        result |= {"model": model, "clients": args.clients, "seconds": args.load}
        if args.json:
            print(json.dumps(result))
        else:
            print(
                f"load: {args.clients} clients for {args.load:.0f} s on /act (K=1, N=4, {model}): "
                f"{result['requests']} requests, {result['errors']} errors, p50 {result['p50_ms']:.2f} ms, "
                f"p99 {result['p99_ms']:.2f} ms, {result['requests_per_s']:.0f} req/s"
            )
        return 1 if result["errors"] else 0
    results: dict = {"model": model, "obs_dim": card.obs_dim, "cases": {}}
    with (
        Server("service.app:app", env) as service,
        Server("service.app:app", env | {"TRFP_BATCHING": "false"}) as unbatched,
        Server("tools.serve_bench:echo_app", env) as bare,
    ):
        for name, (body, raw) in cases.items():
            rows = len(body.get("observations") or [1])
            case = {"ort_compute_ms": ort_compute_ms(args.model_dir, model, body), "raw": raw}
            for label, server in (("service", service), ("no batching", unbatched), ("echo", bare)):
                encoded = raw and label != "echo"
                case[label] = {
                    "c1": sequential(server.url, body, args.requests, encoded),
                    "c16": concurrent(server.url, body, 16, args.seconds, encoded),
                }
            case["p50_ratio_c1"] = case["service"]["c1"]["p50_ms"] / case["echo"]["c1"]["p50_ms"]
            case["throughput_ratio_c16"] = (
                case["service"]["c16"]["requests_per_s"] / case["echo"]["c16"]["requests_per_s"]
            )
            case["batching_gain_c16"] = (
                case["service"]["c16"]["requests_per_s"] / case["no batching"]["c16"]["requests_per_s"]
            )
            case["actions_per_s_c1"] = case["service"]["c1"]["requests_per_s"] * rows
            case["echo_observations_per_s_c1"] = case["echo"]["c1"]["requests_per_s"] * rows
            case["actions_ratio_c1"] = case["actions_per_s_c1"] / case["echo_observations_per_s_c1"]
            results["cases"][name] = case
    if args.json:
        print(json.dumps(results))
        return 0
    print(f"model {model} (obs_dim {card.obs_dim}), service vs bare FastAPI echo on 127.0.0.1")
    head = f"{'case':24}{'':12}{'p50 ms':>9}{'p99 ms':>9}{'req/s':>9}{'c16 p50':>9}{'c16 req/s':>11}{'errors':>8}"
    print(head)
    for name, case in results["cases"].items():
        for label in ("service", "no batching", "echo"):
            c1, c16 = case[label]["c1"], case[label]["c16"]
            print(
                f"{name:24}{label:12}{c1['p50_ms']:9.2f}{c1['p99_ms']:9.2f}{c1['requests_per_s']:9.0f}"
                f"{c16['p50_ms']:9.2f}{c16['requests_per_s']:11.0f}{c16['errors']:8d}"
            )
        print(
            f"{'':24}service/echo: p50 c1 {case['p50_ratio_c1']:.2f}x, actions/s c1 {case['actions_ratio_c1']:.2f}x, "
            f"throughput c16 {case['throughput_ratio_c16']:.2f}x; batching c16 {case['batching_gain_c16']:.2f}x; "
            f"ORT compute {case['ort_compute_ms']:.3f} ms/call"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
