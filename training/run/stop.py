"""Ctrl-C and SIGTERM as a request to stop at the next consistent point (torch-free).

Both trainers (``training.train`` and the SAC baseline ``training.baselines``) install it
around their loop, write a checkpoint when it is set, and exit with 128 + the signal.
"""

from __future__ import annotations

import signal


class StopRequest:
    """Set by SIGINT or SIGTERM while installed; the loop then stops and checkpoints."""

    def __init__(self) -> None:
        self.signal = 0
        self._previous: dict = {}

    def __enter__(self) -> StopRequest:
        self._previous = {s: signal.signal(s, self._request) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *_exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        if self.signal:
            # The process is on its way out with its checkpoint written: a repeated SIGTERM
            # (a stopping sweep and its task both send one) must not kill it with -15 while
            # the interpreter shuts down, which resets Python's own handlers to the default.
            signal.signal(signal.SIGTERM, signal.SIG_IGN)

    def _request(self, signum, _frame) -> None:
        self.signal = signum
