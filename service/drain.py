"""Draining shutdown: no request accepted before SIGTERM is lost, and readiness fails first.

On SIGTERM (what Docker, compose and Kubernetes send to stop a replica):

1. at once, readiness fails (``/readyz``, ``/v2/health/ready`` answer 503, gRPC
   ``ServerReady`` false) and every HTTP answer carries ``Connection: close``, so that
   keep-alive clients reconnect (elsewhere, through a balancer) instead of holding a
   connection that is about to close; everything else is served as before;
2. after ``TRFP_DRAIN_DELAY_S`` (Kubernetes' preStop delay: time for balancers and
   endpoint controllers to stop sending here) the HTTP and gRPC ports close: new
   connections are refused, which a balancer retries on another replica;
3. requests in flight finish, within ``TRFP_DRAIN_TIMEOUT_S``; then the process exits.

A second SIGTERM skips what is left of the delay. uvicorn does step 3 itself (its
graceful shutdown, which this module bounds by setting its ``timeout_graceful_shutdown``
when ``--timeout-graceful-shutdown`` was not given); SIGINT (Ctrl-C) keeps uvicorn's
own behaviour. Under another server, or off the main thread (``TestClient``), nothing is
taken over and the service stops as before.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING

import grpc

from service.core import ActingCore

if TYPE_CHECKING:
    from uvicorn import Server

log = logging.getLogger("trfp.service")


def uvicorn_server(handler: object) -> Server | None:
    """The ``uvicorn.Server`` whose ``handle_exit`` is ``handler``, else None."""
    try:
        from uvicorn import Server
    except ImportError:  # served by something else
        return None
    owner = getattr(handler, "__self__", None)
    return owner if isinstance(owner, Server) and getattr(handler, "__name__", "") == "handle_exit" else None


class Drain:
    """SIGTERM handling of one service process (see the module docstring)."""

    def __init__(self, core: ActingCore, delay_s: float, timeout_s: float, grpc_server: grpc.aio.Server | None = None):
        self.core, self.delay_s, self.timeout_s, self.grpc_server = core, delay_s, timeout_s, grpc_server
        # uvicorn's SIGTERM handler, called once the delay is over.
        self._uvicorn_exit: Callable[[int, FrameType | None], None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._skip_delay = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._grpc_stop: asyncio.Future | None = None

    def install(self) -> bool:
        """Take SIGTERM over from uvicorn; False (and nothing changed) where that cannot be done."""
        if threading.current_thread() is not threading.main_thread():
            return False  # TestClient runs the lifespan in a thread: signals are not ours to take
        previous = signal.getsignal(signal.SIGTERM)
        server = uvicorn_server(previous)
        if server is None:
            log.warning("not served by uvicorn's CLI: SIGTERM stops the service without draining")
            return False
        if server.config.timeout_graceful_shutdown is None:
            server.config.timeout_graceful_shutdown = self.timeout_s
        self._uvicorn_exit, self._loop = previous, asyncio.get_running_loop()
        signal.signal(signal.SIGTERM, self._on_sigterm)
        return True

    def _on_sigterm(self, signum: int, frame: FrameType | None) -> None:
        # Runs in the main thread between two bytecodes of whatever the loop was doing:
        # set the flag (readiness fails from the next request on) and hand the rest to the loop.
        assert self._loop is not None
        if self.core.draining:
            self._loop.call_soon_threadsafe(self._skip_delay.set)
            return
        self.core.draining = True
        self._loop.call_soon_threadsafe(self._start)

    def _start(self) -> None:
        self._task = asyncio.ensure_future(self._drain())

    async def _drain(self) -> None:
        log.info(
            "SIGTERM: readiness fails now; serving %g s more, then the ports close and requests in flight "
            "have %g s to finish",
            self.delay_s,
            self.timeout_s,
        )
        try:
            await asyncio.wait_for(self._skip_delay.wait(), self.delay_s)
        except TimeoutError:  # the delay is over (3.10's wait_for raises this one)
            pass
        self.stop_grpc()
        # uvicorn's own handler: close the listening socket, close idle connections, wait
        # for the busy ones (bounded by timeout_graceful_shutdown), then the lifespan's shutdown.
        self._uvicorn_exit(signal.SIGTERM, None)

    def stop_grpc(self) -> asyncio.Future | None:
        """Close the gRPC port and let the calls in flight finish within the drain timeout (once)."""
        if self.grpc_server is not None and self._grpc_stop is None:
            self._grpc_stop = asyncio.ensure_future(self.grpc_server.stop(grace=self.timeout_s))
        return self._grpc_stop

    async def close(self) -> None:
        """The lifespan's shutdown: wait for the gRPC calls in flight (HTTP is uvicorn's)."""
        stopping = self.stop_grpc()
        if stopping is not None:
            await stopping
