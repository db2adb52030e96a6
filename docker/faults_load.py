"""The load of docker/faults.sh: clients sending ``/act`` (HTTP) and ``ModelInfer`` (gRPC),
every request's outcome and latency kept, summed up per phase.

    python docker/faults_load.py --http URL --grpc HOST:PORT --key KEY [--seconds 60]
        [--http-clients 8] [--grpc-clients 8] [--rate 10] [--events FILE] [--json FILE]
        [--readiness] [--heavy-clients 0]

Each client keeps one connection (HTTP keep-alive, one gRPC channel) and sends ``--rate``
requests a second, each with a seed of its own (same seed, same answer: every answer is
checked against the first one its seed got). A request that got no answer is sent again as
the trfp clients do it (``clients.retry``: ``--retries`` 3, backoff from 0.1 s): "failed"
counts those that still got none; "retried" counts the retries, what the balancer and the
replicas did not absorb themselves (``--retries 0`` measures them alone).

The first ``--warmup`` seconds (connections opening, caches filling) are a phase of their
own, left out of the comparison of latencies but not of the count of failures.

``--events FILE``: this writes ``<unix time> start`` there after the warm-up; faults.sh
appends ``<unix time> <fault>`` as it injects each fault. The phases are the spans between
two events: the first ("calm") from the start to the first fault. A request belongs to the
phase in which it was sent.

``--readiness``: a readiness-gated client, as a balancer or an endpoint controller is: it
polls ``/readyz`` and, once the replica says not ready (it got SIGTERM), starts no new
request, lets those in flight finish, notes when the port closes, and ends.

Prints sent, answered and failed (by kind) requests and p50/p99/max latency per phase and
transport; exits 1 if any request failed (no answer, an answer other than 200/OK, or a
wrong answer), else 0.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import grpc  # noqa: E402
import httpx  # noqa: E402
import numpy as np  # noqa: E402

from clients.grpc_client import reconnect_options, retryable_grpc  # noqa: E402
from clients.remote import RETRY_STATUSES, retryable_http  # noqa: E402
from clients.retry import Retry  # noqa: E402
from protocol import method_path, oip  # noqa: E402

OK = "ok"
SEEDS = 32  # seeds per client: each is answered many times, always the same
# The heaviest request the default limits allow, as raw float32 (--heavy-clients).
HEAVY_ROWS, HEAVY_PARAMS = 1024, {"steps": 32, "candidates": 4, "deterministic": "false"}


@dataclass
class Record:
    """One request: when it was sent (unix time), how long it took, what came of it."""

    transport: str
    sent: float
    latency_s: float
    outcome: str
    instance: str = "?"
    retries: tuple[str, ...] = ()  # the kinds of failure that made the client try again


@dataclass
class Run:
    """What the clients share: the records, the seeds' first answers, the readiness gate."""

    args: argparse.Namespace
    deadline: float
    records: list[Record] = field(default_factory=list)
    answers: dict[tuple, bytes] = field(default_factory=dict)
    gate: asyncio.Event = field(default_factory=asyncio.Event)
    marks: dict[str, float] = field(default_factory=dict)

    def running(self) -> bool:
        """Whether a client should send another request."""
        return time.time() < self.deadline and not self.gate.is_set()

    def check(self, key: tuple, answer: bytes) -> str:
        """OK, or "wrong answer" if this seed was answered otherwise before."""
        first = self.answers.setdefault(key, answer)
        return OK if first == answer else "wrong answer"


async def paced(run: Run, send) -> None:
    """Call ``send(k)`` ``--rate`` times a second until the run ends (late calls go at once)."""
    period, next_at, k = 1.0 / run.args.rate, time.monotonic(), 0
    while run.running():
        await send(k)
        k += 1
        next_at += period
        await asyncio.sleep(max(0.0, next_at - time.monotonic()))


async def with_retries(run: Run, transport: str, send_once) -> None:
    """One request: ``send_once()`` gives (outcome, replica, kind); a failure with a kind (one
    the clients retry) is tried again as ``clients.retry.Retry`` schedules it, the others
    are final. Recorded once, its latency all tries long, with the retries it took."""
    delays, retries = Retry(run.args.retries, run.args.backoff).delays(), []
    sent, started = time.time(), time.perf_counter()
    while True:
        outcome, instance, kind = await send_once()
        delay = next(delays, None) if kind is not None else None
        if delay is None:
            break
        retries.append(kind)
        await asyncio.sleep(delay)
    run.records.append(Record(transport, sent, time.perf_counter() - started, outcome, instance, tuple(retries)))


async def http_try(run: Run, key: tuple, sent, answer) -> tuple[str, str, str | None]:
    """One try of an HTTP request (the coroutine ``sent``): (outcome, replica, the kind of
    failure if the clients retry it); ``answer(reply)`` is what a 200 is checked by."""
    try:
        reply = await sent
    except httpx.HTTPError as exc:
        return type(exc).__name__, "?", retryable_http(exc)
    instance = reply.headers.get("x-trfp-instance", "?")
    if reply.status_code != 200:
        kind = f"http {reply.status_code}" if reply.status_code in RETRY_STATUSES else None
        return f"http {reply.status_code}", instance, kind
    return run.check(key, answer(reply)), instance, None


async def http_client(run: Run, i: int) -> None:
    """One HTTP client: ``/act`` with one observation, one keep-alive connection."""
    args = run.args
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    headers = {"x-api-key": args.key, "content-type": "application/json"}
    async with httpx.AsyncClient(base_url=args.http, headers=headers, timeout=30, limits=limits) as client:

        async def send(k: int) -> None:
            seed = i * SEEDS + k % SEEDS
            body = json.dumps({"model": args.model, "observation": args.obs, "steps": 1, "seed": seed})

            def answer(reply: httpx.Response) -> bytes:
                return json.dumps(reply.json()["action"]).encode()

            await with_retries(
                run, "http", lambda: http_try(run, ("http", seed), client.post("/act", content=body), answer)
            )

        await paced(run, send)


async def heavy_client(run: Run, i: int) -> None:
    """One client of the heaviest allowed requests (``/act/raw``), one after the other."""
    args = run.args
    body = np.full((HEAVY_ROWS, len(args.obs)), 0.1, "<f4").tobytes()
    headers = {"x-api-key": args.key, "content-type": "application/octet-stream"}
    async with httpx.AsyncClient(base_url=args.http, headers=headers, timeout=120) as client:
        k = 0
        while run.running():
            seed = 10_000 + i * SEEDS + k % SEEDS
            params = {"model": args.model, "seed": seed, **HEAVY_PARAMS}

            def send_once(seed=seed, params=params):
                sent = client.post("/act/raw", content=body, params=params)
                return http_try(run, ("heavy", seed), sent, lambda reply: reply.content)

            await with_retries(run, "http heavy", send_once)
            k += 1


async def grpc_client(run: Run, i: int) -> None:
    """One gRPC client: ``ModelInfer`` with one observation, one channel."""
    args = run.args
    request_type, response_type = oip.METHODS["ModelInfer"]
    request = oip.ModelInferRequest(model_name=args.model)
    request.inputs.add(name="observation", datatype="FP32", shape=[1, len(args.obs)])
    request.raw_input_contents.append(np.asarray(args.obs, "<f4").tobytes())
    request.parameters["steps"].int64_param = 1
    metadata = (("x-api-key", args.key),)
    options = reconnect_options(Retry(args.retries, args.backoff))
    async with grpc.aio.insecure_channel(args.grpc, options=options) as channel:
        infer = channel.unary_unary(
            method_path("ModelInfer"),
            request_serializer=request_type.SerializeToString,
            response_deserializer=response_type.FromString,
        )

        async def send(k: int) -> None:
            seed = i * SEEDS + k % SEEDS
            request.parameters["seed"].int64_param = seed

            async def send_once() -> tuple[str, str, str | None]:
                try:
                    call = infer(request, metadata=metadata, timeout=30)
                    reply = await call
                except grpc.aio.AioRpcError as exc:
                    return exc.code().name, "?", retryable_grpc(exc)
                instance = dict(await call.trailing_metadata() or ()).get("x-trfp-instance", "?")
                if not reply.outputs:
                    return "empty", instance, None
                return run.check(("grpc", seed), reply.raw_output_contents[0]), instance, None

            await with_retries(run, "grpc", send_once)

        await paced(run, send)


async def readiness(run: Run) -> None:
    """Close the gate once ``/readyz`` fails; then note when the port closes."""
    async with httpx.AsyncClient(base_url=run.args.http, timeout=5) as client:
        while time.time() < run.deadline:
            try:
                ready = (await client.get("/readyz", headers={"connection": "close"})).status_code == 200
            except httpx.HTTPError:
                ready = False
            if not ready:
                run.marks["readiness failed"] = time.time()
                run.gate.set()
                break
            await asyncio.sleep(0.1)
        while time.time() < run.deadline + 60:
            try:
                await client.get("/healthz", headers={"connection": "close"})
            except httpx.ConnectError:
                run.marks["port closed"] = time.time()
                return
            except httpx.HTTPError:
                pass
            await asyncio.sleep(0.05)


async def main_async(args: argparse.Namespace) -> Run:
    """Run every client to the end; the records."""
    begun = time.time()
    run = Run(args, deadline=begun + args.warmup + args.seconds)
    run.marks["warm-up"] = begun
    tasks = [http_client(run, i) for i in range(args.http_clients)]
    tasks += [grpc_client(run, args.http_clients + i) for i in range(args.grpc_clients)]
    tasks += [heavy_client(run, i) for i in range(args.heavy_clients)]
    if args.readiness:
        tasks.append(readiness(run))

    async def start() -> None:
        await asyncio.sleep(args.warmup)
        run.marks["start"] = time.time()
        if args.events:
            with open(args.events, "a") as events:
                events.write(f"{run.marks['start']:.3f} start\n")

    await asyncio.gather(start(), *tasks)
    run.marks["end"] = time.time()
    return run


def phases(run: Run, events: Path | None) -> list[tuple[str, float, float]]:
    """(name, from, to) of each phase: calm up to the first fault, then fault to fault."""
    faults: list[tuple[float, str]] = []
    if events is not None and events.exists():
        for line in events.read_text().splitlines():
            when, _, name = line.partition(" ")
            if name != "start":
                faults.append((float(when), name))
    bounds = [(run.marks["warm-up"], "warm-up"), (run.marks["start"], "calm"), *sorted(faults)]
    end = max(run.marks["end"], *(r.sent for r in run.records)) + 1
    return [(name, start, bounds[i + 1][0] if i + 1 < len(bounds) else end) for i, (start, name) in enumerate(bounds)]


def summary(records: list[Record]) -> dict:
    """Sent, answered, failed by kind, latency percentiles (answered requests) and answers by replica."""
    answered = np.array([r.latency_s for r in records if r.outcome == OK]) * 1e3
    failed = Counter(r.outcome for r in records if r.outcome != OK)
    retried = Counter(kind for r in records for kind in r.retries)
    out = {"sent": len(records), "answered": int(answered.size), "failed": dict(failed), "retried": dict(retried)}
    if answered.size:
        out |= {
            "p50_ms": float(np.percentile(answered, 50)),
            "p99_ms": float(np.percentile(answered, 99)),
            "max_ms": float(answered.max()),
        }
    out["by_replica"] = dict(Counter(r.instance for r in records if r.outcome == OK))
    return out


def longest_silences(run: Run) -> dict[str, tuple[float, float]]:
    """Per replica, the longest time it answered nothing (from when, how long; seconds from
    the start): a replica down, restarting or drained, while the others answered."""
    done: dict[str, list[float]] = defaultdict(list)
    for r in run.records:
        if r.outcome == OK:
            done[r.instance].append(r.sent + r.latency_s)
    out = {}
    for instance, times in done.items():
        times = [run.marks["start"], *sorted(times), run.marks["end"]]
        gap, at = max((b - a, a) for a, b in zip(times, times[1:]))
        out[instance] = (round(at - run.marks["start"], 2), round(gap, 2))
    return out


def report(run: Run, events: Path | None) -> dict:
    """Per phase and transport (and all together), and the drain marks; printed as a table."""
    table: dict = {"phases": {}, "marks": {k: round(v - run.marks["start"], 3) for k, v in run.marks.items()}}
    for name, start, end in phases(run, events):
        inside = [r for r in run.records if start <= r.sent < end]
        by_transport = defaultdict(list)
        for r in inside:
            by_transport[r.transport].append(r)
        entry = {"from_s": round(start - run.marks["start"], 3), "to_s": round(end - run.marks["start"], 3)}
        # "all": the light requests (HTTP and gRPC); the heavy ones have their own row.
        entry["all"] = summary([r for r in inside if r.transport != "http heavy"])
        entry |= {transport: summary(rs) for transport, rs in sorted(by_transport.items())}
        table["phases"][name] = entry
    table["total"] = summary(run.records)
    table["longest_silence"] = longest_silences(run)
    closed = run.marks.get("port closed")
    if closed is not None:  # the drain at work: answers that came after the port had closed
        late = [r for r in run.records if r.outcome == OK and r.sent + r.latency_s > closed]
        table["answered_after_port_closed"] = len(late)
    calm = table["phases"]["calm"]["all"].get("p99_ms")
    if calm:
        table["p99_vs_calm"] = {
            name: round(entry["all"]["p99_ms"] / calm, 2)
            for name, entry in table["phases"].items()
            if name not in ("warm-up", "calm") and "p99_ms" in entry["all"]
        }
    return table


def print_report(table: dict) -> None:
    """The table, human-readable."""
    print(
        f"{'phase':<14} {'from-to s':<12} {'transport':<11} {'sent':>6} {'answered':>8}  p50/p99/max ms      "
        "failed | client retries"
    )
    for name, entry in table["phases"].items():
        span = f"{entry['from_s']:.1f}-{entry['to_s']:.1f}"
        for transport, s in entry.items():
            if not isinstance(s, dict):
                continue
            lat = f"{s['p50_ms']:.1f}/{s['p99_ms']:.1f}/{s['max_ms']:.1f}" if "p50_ms" in s else "-"
            failed = ", ".join(f"{k}: {n}" for k, n in sorted(s["failed"].items())) or "0"
            retried = ", ".join(f"{k}: {n}" for k, n in sorted(s["retried"].items())) or "0"
            row = f"{name:<14} {span:<12} {transport:<11} {s['sent']:>6} {s['answered']:>8}  {lat:<19} {failed}"
            print(f"{row} | {retried}")
    t = table["total"]
    print(f"total: {t['sent']} sent, {t['answered']} answered, failed: {t['failed'] or 0}")
    print(f"client retries: {t['retried'] or 0}")
    for name, entry in table["phases"].items():
        print(f"answered by replica, {name}: {entry['all']['by_replica']}")
    for instance, (at, gap) in table["longest_silence"].items():
        print(f"replica {instance} answered nothing for {gap} s from {at} s")
    if table.get("p99_vs_calm"):
        print("p99 of each fault phase / calm p99: " + ", ".join(f"{k} {v}x" for k, v in table["p99_vs_calm"].items()))
    if "answered_after_port_closed" in table:
        print(f"answered after the port closed: {table['answered_after_port_closed']}")
    marks = {k: v for k, v in table["marks"].items() if k not in ("warm-up", "start", "end")}
    if marks:
        print("marks (s from the start): " + ", ".join(f"{k} {v}" for k, v in marks.items()))


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--http", required=True, help="base URL, e.g. http://127.0.0.1:18180")
    p.add_argument("--grpc", default=None, help="gRPC host:port (needed with --grpc-clients > 0)")
    p.add_argument("--key", required=True, help="the API key")
    p.add_argument("--model", default="InvertedPendulum-v5")
    p.add_argument("--obs", type=float, nargs="+", default=[0.0, 0.1, 0.0, -0.1], help="the observation sent")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--http-clients", type=int, default=8)
    p.add_argument("--grpc-clients", type=int, default=8)
    p.add_argument("--heavy-clients", type=int, default=0, help="clients of the heaviest allowed request")
    p.add_argument("--rate", type=float, default=10.0, help="requests a second per client")
    p.add_argument(
        "--retries",
        type=int,
        default=3,
        help="retries of a request that got no answer, as the clients make them (clients/retry.py); 0: none",
    )
    p.add_argument("--backoff", type=float, default=0.1, help="wait before the first retry (doubling)")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds of load before the calm phase")
    p.add_argument("--events", type=Path, default=None, help="the events file shared with faults.sh")
    p.add_argument("--records", type=Path, default=None, help="write every request here (CSV) too")
    p.add_argument("--readiness", action="store_true", help="stop sending once /readyz fails")
    p.add_argument("--json", type=Path, default=None, help="also write the report here as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run, report; 1 if any request failed."""
    args = build_parser().parse_args(argv)
    if args.grpc_clients and not args.grpc:
        raise SystemExit("--grpc is needed with --grpc-clients")
    run = asyncio.run(main_async(args))
    table = report(run, args.events)
    print_report(table)
    if args.json is not None:
        args.json.write_text(json.dumps(table, indent=1))
    if args.records is not None:
        with open(args.records, "w") as out:
            out.write("transport,sent_s,latency_ms,outcome,instance\n")
            for r in sorted(run.records, key=lambda r: r.sent):
                sent = r.sent - run.marks["start"]
                out.write(f"{r.transport},{sent:.4f},{r.latency_s * 1e3:.2f},{r.outcome},{r.instance}\n")
    return 1 if table["total"]["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
