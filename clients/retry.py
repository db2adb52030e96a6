"""Bounded retries with exponential backoff, for calls that are safe to send twice.

Every call the clients make is pure: ``/act``, ``/act/raw`` and ``ModelInfer`` give the
same answer for the same request and seed, and the metadata calls read only. So a call
that got no answer (the connection was refused or reset, or timed out: a replica died,
restarted or is draining) may be sent again, to the same address (a balancer, or the
replica once it is back). A call the service answered is never sent again, whatever the
answer (a 4xx, or a gRPC status other than UNAVAILABLE: retrying cannot change it).
"""

from __future__ import annotations

import random
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TypeVar

T = TypeVar("T")


@dataclass
class Retry:
    """How often and how patiently a call is sent again.

    ``retries`` more tries after the first (0: none); before try ``i`` (from 0) the client
    waits ``min(max_backoff_s, backoff_s * 2**i)`` scaled by a random factor in [0.5, 1]
    (clients that failed together do not retry together). ``made`` counts the retries
    made, by the kind of failure that caused them.
    """

    retries: int = 3
    backoff_s: float = 0.1
    max_backoff_s: float = 1.0
    made: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        if self.retries < 0 or self.backoff_s < 0 or self.max_backoff_s < 0:
            raise ValueError("retries, backoff_s and max_backoff_s must be 0 or more")

    def delays(self) -> Iterator[float]:
        """The wait before each retry, in seconds."""
        for i in range(self.retries):
            yield min(self.max_backoff_s, self.backoff_s * 2**i) * random.uniform(0.5, 1.0)

    def call(self, send: Callable[[], T], retryable: Callable[[Exception], str | None]) -> T:
        """``send()``, sent again while it fails with an exception that ``retryable`` names
        (the kind, counted in ``made``; None: raise it now) and retries are left."""
        delays = None  # made at the first failure: a call that succeeds pays nothing for retries
        while True:
            try:
                return send()
            except Exception as exc:
                kind = retryable(exc)
                if kind is not None and delays is None:
                    delays = self.delays()
                delay = next(delays, None) if kind is not None else None
                if delay is None:
                    raise
                self.made[kind] += 1
                time.sleep(delay)
