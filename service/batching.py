"""Dynamic batching: concurrent requests for the same model and sampler settings share
one ONNX Runtime call.

A request that finds no call in flight for its key runs at once, with no queue and no
task (a lone request is never delayed); a small one (``inline_max_work`` actor
evaluations or fewer) even runs on the event loop itself, cheaper than a worker thread's
round trip. Requests that arrive while a call runs in a worker thread wait for it and
then go together, up to ``max_rows`` observations per call; a request of ``max_rows``
or more runs at once, beside other calls. ``max_wait_us`` > 0 instead holds every first
request that long to gather more (Triton's ``max_queue_delay_microseconds``): more
throughput under load, more latency for everyone.

Each request draws its own noise before it is queued, so its actions are exactly those
it would get alone (same seed, same actions).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import defaultdict, deque
from dataclasses import dataclass

import numpy as np

from model_format import actor_evaluations
from model_format.runtime import Actions, OnnxPolicy

# Calls this small (rows x actor evaluations per action) run on the event loop itself:
# ~0.2 ms of ONNX Runtime is cheaper than the ~0.1-0.3 ms round trip through a worker
# thread, and the loop is held for no longer than parsing a large request would hold it.
INLINE_MAX_WORK = 64


def runs_inline(work: int, deterministic: bool, inline_max_work: int = INLINE_MAX_WORK) -> bool:
    """Whether a call runs on the event loop: a small deterministic one, which is one
    ``policy.onnx`` call. A stochastic sample is one call per step (``actor.onnx``), each
    with its own overhead: even a small one would hold the loop for milliseconds."""
    return deterministic and work <= inline_max_work


def call_work(policy: OnnxPolicy, rows: int, steps: int, candidates: int, deterministic: bool) -> int:
    """Actor evaluations of one call, rows x candidates counted."""
    return rows * candidates * actor_evaluations(policy.plan(steps, deterministic))


async def run_policy(
    policy: OnnxPolicy,
    obs,
    u0,
    eps,
    steps: int,
    deterministic: bool,
    inline_max_work: int = INLINE_MAX_WORK,
    heavy: asyncio.Semaphore | None = None,
    work: int | None = None,
    slot_held: bool = False,
) -> Actions:
    """``policy.act_with_noise``: inline when small (returns without suspending), else in a
    worker thread (ONNX Runtime releases the GIL: the event loop keeps accepting requests).
    ``work`` is the call's ``call_work``, when the caller has it already.

    ``heavy`` bounds the worker-thread calls running at once (``slot_held``: the caller
    has taken the slot already). A call holds its slot until its thread is done, even when
    the request waiting for it was dropped at its deadline (a running ONNX Runtime call
    cannot be stopped), so dropped work never piles up.
    """
    if work is None:
        work = call_work(policy, obs.shape[0], steps, u0.shape[1], deterministic)
    if not slot_held and runs_inline(work, deterministic, inline_max_work):
        return policy.act_with_noise(obs, u0, eps, steps, deterministic)
    loop = asyncio.get_running_loop()
    if heavy is None:
        return await loop.run_in_executor(None, policy.act_with_noise, obs, u0, eps, steps, deterministic)
    if not slot_held:
        await heavy.acquire()
    try:
        future = loop.run_in_executor(None, policy.act_with_noise, obs, u0, eps, steps, deterministic)
    except BaseException:
        heavy.release()
        raise
    future.add_done_callback(lambda _done: heavy.release())
    return await asyncio.shield(future)


@dataclass(eq=False)  # compared by identity: a dropped request leaves its queue by ``remove``
class _Pending:
    obs: np.ndarray
    u0: np.ndarray
    eps: np.ndarray
    future: asyncio.Future


class Batcher:
    """Merges concurrent ``act`` calls per (model, steps, candidates, deterministic)."""

    def __init__(self, max_rows: int, max_wait_us: int = 0, inline_max_work: int = INLINE_MAX_WORK):
        self.max_rows, self.max_wait_s = max_rows, max_wait_us / 1e6
        self.inline_max_work = inline_max_work
        self.heavy: asyncio.Semaphore | None = None  # set by the acting core (TRFP_HEAVY_CONCURRENCY)
        self._queues: dict[tuple, deque[_Pending]] = defaultdict(deque)
        self._running: set[tuple] = set()
        self.calls = 0  # ONNX Runtime calls made (for tests and the benchmark)

    async def act(
        self,
        policy: OnnxPolicy,
        obs: np.ndarray,
        steps: int,
        candidates: int,
        deterministic: bool,
        seed: int | None,
        work: int | None = None,
    ) -> Actions:
        """This request's actions, computed in a shared call when others are waiting
        (``work``: the request's ``call_work``, when the caller has it already)."""
        u0, eps = policy.noise(obs.shape[0], steps, candidates, deterministic, seed)
        if obs.shape[0] >= self.max_rows:  # nothing to merge with: run now, beside other calls
            self.calls += 1
            return await run_policy(policy, obs, u0, eps, steps, deterministic, self.inline_max_work, self.heavy, work)
        key = (id(policy), steps, candidates, deterministic)
        if key not in self._running and self.max_wait_s == 0:
            # Alone: run at once, without a queue or a task; requests that come while it
            # runs in a worker thread queue behind it and go together when it is done.
            self.calls += 1
            self._running.add(key)
            try:
                return await run_policy(
                    policy, obs, u0, eps, steps, deterministic, self.inline_max_work, self.heavy, work
                )
            finally:
                if self._queues.get(key):
                    asyncio.create_task(self._drain(key, policy, steps, deterministic))  # keeps the key running
                else:
                    self._running.discard(key)
                    self._queues.pop(key, None)
        pending = _Pending(obs, u0, eps, asyncio.get_running_loop().create_future())
        self._queues[key].append(pending)
        if key not in self._running:
            self._running.add(key)
            asyncio.create_task(self._drain(key, policy, steps, deterministic))
        try:
            return await pending.future
        except asyncio.CancelledError:
            # Dropped at its deadline while queued: it leaves the queue now, with its arrays,
            # so requests that time out cannot pile up behind a busy slot (TRFP_MAX_QUEUED
            # counts only the requests still waiting).
            queue = self._queues.get(key)
            if queue is not None:
                with contextlib.suppress(ValueError):
                    queue.remove(pending)
            raise

    async def _drain(self, key: tuple, policy: OnnxPolicy, steps: int, deterministic: bool) -> None:
        queue = self._queues[key]
        per_row = call_work(policy, 1, steps, key[2], deterministic)
        try:
            if self.max_wait_s > 0:
                await asyncio.sleep(self.max_wait_s)
            while queue:
                held = False
                if self.heavy is not None and not runs_inline(
                    self._next_group(queue)[1] * per_row, deterministic, self.inline_max_work
                ):
                    # The slot first, then the group: the requests stay in the queue while the
                    # call waits, so one dropped at its deadline meanwhile leaves it (and frees
                    # its arrays) instead of waiting in a group nobody wants.
                    await self.heavy.acquire()
                    held = True
                taken = [queue.popleft() for _ in range(self._next_group(queue)[0])]
                group = [p for p in taken if not p.future.done()]
                if not group:
                    if held:
                        self.heavy.release()
                    continue
                obs = np.concatenate([p.obs for p in group])
                u0 = np.concatenate([p.u0 for p in group])
                eps = np.concatenate([p.eps for p in group], axis=1)
                self.calls += 1
                try:
                    result = await run_policy(
                        policy, obs, u0, eps, steps, deterministic, self.inline_max_work, self.heavy,
                        work=len(obs) * per_row, slot_held=held,
                    )  # fmt: skip
                except Exception as exc:  # hand the failure to every waiting request
                    for p in group:
                        if not p.future.done():
                            p.future.set_exception(exc)
                    continue
                start = 0
                for p in group:
                    end = start + len(p.obs)
                    if not p.future.done():
                        p.future.set_result(Actions(result.actions[start:end], result.q_values[start:end], result.nfe))
                    start = end
        finally:
            self._running.discard(key)
            if not queue:
                self._queues.pop(key, None)

    def _next_group(self, queue: deque[_Pending]) -> tuple[int, int]:
        """The next call's extent: how many queue entries it takes from the left and the rows
        of those still waiting (oldest first, up to ``max_rows``; an entry whose waiter is
        gone, its future done, is taken and skipped)."""
        taken = rows = 0
        for pending in queue:
            if not pending.future.done():
                if rows and rows + len(pending.obs) > self.max_rows:
                    break
                rows += len(pending.obs)
            taken += 1
        return taken, rows
