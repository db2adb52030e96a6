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

    def _request(self, signum, _frame) -> None:
        self.signal = signum
