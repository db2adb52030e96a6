"""Dynamic batching, wide sessions and concurrent clients."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from tests.conftest import SERVED_MODEL

MODEL = "MultiGoal-v0"


@pytest.mark.parametrize("deterministic", [True, False])
def test_batcher_merges_concurrent_calls_and_returns_each_its_own_actions(deterministic):
    import asyncio

    from model_format.runtime import OnnxPolicy
    from service.batching import Batcher

    policy = OnnxPolicy(SERVED_MODEL)
    rng = np.random.default_rng(0)
    requests = [(rng.standard_normal((int(rng.integers(1, 4)), 2)).astype(np.float32), 100 + i) for i in range(24)]

    async def run(batcher):
        return await asyncio.gather(*(batcher.act(policy, obs, 2, 3, deterministic, seed) for obs, seed in requests))

    batcher = Batcher(max_rows=16, inline_max_work=0)  # every call through a worker thread
    results = asyncio.run(run(batcher))
    assert batcher.calls < len(requests)  # merged
    for (obs, seed), result in zip(requests, results):
        alone = policy.act(obs, 2, 3, deterministic, seed)
        np.testing.assert_allclose(result.actions, alone.actions, atol=1e-6)
        np.testing.assert_allclose(result.q_values, alone.q_values, atol=1e-5)
        assert result.nfe == alone.nfe
    # A lone request runs at once, in one call of its own; a small one on the event loop.
    lone = Batcher(max_rows=16)
    obs = requests[0][0]
    result = asyncio.run(lone.act(policy, obs, 1, 1, True, 0))
    assert lone.calls == 1
    np.testing.assert_allclose(result.actions, policy.act(obs, 1, 1, True, 0).actions, atol=1e-6)
    # Small requests computed inline give the same actions as merged ones.
    inline = Batcher(max_rows=16)
    for (obs, seed), merged in zip(requests, asyncio.run(run(inline))):
        np.testing.assert_allclose(merged.actions, policy.act(obs, 2, 3, deterministic, seed).actions, atol=1e-6)


def test_only_small_deterministic_calls_run_on_the_event_loop():
    # A stochastic sample is one ONNX Runtime call per step: even a small one would hold
    # the loop (and health checks) for milliseconds, so it goes to a worker thread.
    import asyncio
    import threading

    from model_format.runtime import OnnxPolicy
    from service.batching import INLINE_MAX_WORK, Batcher, runs_inline

    assert runs_inline(INLINE_MAX_WORK, True) and not runs_inline(INLINE_MAX_WORK + 1, True)
    assert not runs_inline(1, False)
    policy = OnnxPolicy(SERVED_MODEL)
    threads = []
    real = policy.act_with_noise
    policy.act_with_noise = lambda *args: threads.append(threading.current_thread()) or real(*args)
    obs = np.zeros((1, 2), np.float32)
    for deterministic in (True, False):
        asyncio.run(Batcher(max_rows=16).act(policy, obs, 2, 1, deterministic, 0))  # 3 evaluations each
    assert threads[0] is threading.main_thread() and threads[1] is not threading.main_thread()


def test_requests_dropped_at_their_deadline_cost_no_call():
    import asyncio

    from model_format.runtime import OnnxPolicy
    from service.batching import Batcher

    policy = OnnxPolicy(SERVED_MODEL)
    made = []
    real = policy.act_with_noise
    policy.act_with_noise = lambda *args: made.append(len(args[0])) or real(*args)
    obs = np.zeros((1, 2), np.float32)

    async def scenario():
        batcher = Batcher(max_rows=16, inline_max_work=0)
        batcher.heavy = asyncio.Semaphore(1)
        await batcher.heavy.acquire()  # a heavy call of another request holds the only slot
        first = asyncio.create_task(batcher.act(policy, obs, 1, 4, True, 0))  # waits for the slot
        queued = [asyncio.create_task(batcher.act(policy, obs, 1, 4, True, i)) for i in (1, 2)]
        await asyncio.sleep(0.01)
        first.cancel()  # its deadline: the queued two are drained, the drain waits for the slot
        await asyncio.sleep(0.01)
        for task in queued:
            task.cancel()  # their deadline too, before the slot frees
        await asyncio.sleep(0.01)
        assert sum(map(len, batcher._queues.values())) == 0  # they left the queue with their arrays
        batcher.heavy.release()
        await asyncio.sleep(0.05)
        late = [asyncio.create_task(batcher.act(policy, obs, 1, 4, True, 9))]
        # and requests dropped while they were queued are skipped when the queue drains
        await batcher.heavy.acquire()
        blocked = asyncio.create_task(batcher.act(policy, obs, 1, 4, True, 3))
        waiting = [asyncio.create_task(batcher.act(policy, obs, 1, 4, True, i)) for i in (4, 5)]
        await asyncio.sleep(0.01)
        for task in waiting:
            task.cancel()
        await asyncio.sleep(0.01)
        batcher.heavy.release()
        result = await blocked
        return batcher, await asyncio.gather(*late), result

    batcher, late, result = asyncio.run(scenario())
    assert made == [1, 1]  # the late request and the blocked one: no call for a dropped request
    np.testing.assert_allclose(result.actions, policy.act(obs, 1, 4, True, 3).actions, atol=1e-6)
    assert late[0].actions.shape == (1, 2)


def test_batcher_max_wait_gathers_small_requests_into_one_call():
    import asyncio

    from model_format.runtime import OnnxPolicy
    from service.batching import Batcher

    policy = OnnxPolicy(SERVED_MODEL)
    obs = [np.full((1, 2), 0.1 * i, np.float32) for i in range(5)]

    async def run(batcher):
        return await asyncio.gather(*(batcher.act(policy, o, 1, 4, True, i) for i, o in enumerate(obs)))

    waiting = Batcher(max_rows=16, max_wait_us=20_000)
    results = asyncio.run(run(waiting))
    assert waiting.calls == 1  # held 20 ms, then one call for all five (small ones would run inline alone)
    for i, (o, result) in enumerate(zip(obs, results)):
        np.testing.assert_allclose(result.actions, policy.act(o, 1, 4, True, i).actions, atol=1e-6)
    inline = Batcher(max_rows=16)  # no wait: each small request runs alone, on the event loop
    asyncio.run(run(inline))
    assert inline.calls == 5


def test_wide_sessions_serve_large_calls_with_the_same_actions():
    from model_format.runtime import WIDE_MIN_WORK, OnnxPolicy

    narrow, wide = OnnxPolicy(SERVED_MODEL, 1), OnnxPolicy(SERVED_MODEL, 1, wide_threads=2)
    assert wide.wide is not wide.narrow and narrow.wide is narrow.narrow
    obs = np.random.default_rng(1).standard_normal((WIDE_MIN_WORK, 2)).astype(np.float32)
    for deterministic in (True, False):
        a, b = narrow.act(obs, 2, 4, deterministic, 7), wide.act(obs, 2, 4, deterministic, 7)
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-6)
        np.testing.assert_allclose(a.q_values, b.q_values, atol=1e-5)


def test_concurrent_clients_each_get_their_own_actions(live_server):
    import asyncio

    bodies = [{"observation": [0.1 * i, -0.05 * i], "seed": i, "steps": 1} for i in range(32)]

    async def fire():
        async with httpx.AsyncClient(base_url=live_server, timeout=30) as http:
            return await asyncio.gather(*(http.post("/act", json=b) for b in bodies))

    replies = asyncio.run(fire())
    with httpx.Client(base_url=live_server, timeout=30) as http:
        for body, reply in zip(bodies, replies):
            assert reply.status_code == 200
            assert reply.json()["action"] == http.post("/act", json=body).json()["action"]


def test_requests_dropped_while_the_slot_is_busy_free_their_arrays_at_once():
    # A stream of requests timing out behind a busy heavy slot must not pile up in memory:
    # each one's observations leave the batcher when it is dropped, not when the slot frees.
    import asyncio
    import gc
    import weakref

    from model_format.runtime import OnnxPolicy
    from service.batching import Batcher

    policy = OnnxPolicy(SERVED_MODEL)

    async def scenario():
        batcher = Batcher(max_rows=16, inline_max_work=0)
        batcher.heavy = asyncio.Semaphore(1)
        await batcher.heavy.acquire()  # another request's heavy call holds the only slot
        first = asyncio.create_task(batcher.act(policy, np.zeros((1, 2), np.float32), 1, 4, True, 0))
        await asyncio.sleep(0.01)  # waits for the slot: the next requests of its key queue behind it
        alive = []
        for i in range(20):
            obs = np.full((1, 2), 0.01 * i, np.float32)
            alive.append(weakref.ref(obs))
            task = asyncio.create_task(batcher.act(policy, obs, 1, 4, True, i))
            del obs
            await asyncio.sleep(0.005)
            task.cancel()  # its deadline
            await asyncio.sleep(0)
        del task  # a cancelled task keeps its frame (and the arrays) through its exception
        await asyncio.sleep(0.01)
        gc.collect()
        held = sum(ref() is not None for ref in alive)
        batcher.heavy.release()
        answered = await first
        # And behind a drain that waits for the slot (its first request dropped too).
        await batcher.heavy.acquire()
        lone = asyncio.create_task(batcher.act(policy, np.zeros((1, 2), np.float32), 1, 4, True, 0))
        await asyncio.sleep(0.01)
        obs = np.ones((1, 2), np.float32)
        alive = [weakref.ref(obs)]
        queued = asyncio.create_task(batcher.act(policy, obs, 1, 4, True, 1))
        del obs
        await asyncio.sleep(0.01)
        lone.cancel()  # the drain starts and waits for the slot
        await asyncio.sleep(0.01)
        queued.cancel()
        await asyncio.sleep(0.01)
        del queued, lone
        gc.collect()
        held += sum(ref() is not None for ref in alive)
        batcher.heavy.release()
        await asyncio.sleep(0.01)
        return held, answered

    held, first = asyncio.run(scenario())
    assert held == 0
    assert first.actions.shape == (1, 2)  # the request still waiting is answered
