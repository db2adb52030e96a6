"""The transport-neutral acting core: authenticate, find the model, check the request, act.

Every transport (``/act`` and ``/act/raw`` in ``service.routes.act``, the Open Inference
Protocol over HTTP and gRPC through ``service.tensors``) is a thin adapter that translates
its own body into observations, with the domain checks here (``check_batch_size``,
``check_width``), and calls ``ActingCore.act``; refusals are the domain errors of
``service.errors``, never a transport's own exception types. Nothing here knows a content
type, a header or a message class.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from typing import NamedTuple

import numpy as np

from model_format.runtime import Actions, OnnxPolicy
from service.auth import Credentials, key_refusal
from service.batching import Batcher, call_work, run_policy, runs_inline
from service.errors import (
    RETRY_AFTER_S,
    ClientGone,
    DeadlineExceeded,
    InvalidInput,
    OverLimit,
    Overloaded,
    Unauthenticated,
    UnknownModel,
    shown,
)
from service.metrics import BATCH, NFE
from service.registry import ModelRegistry
from service.settings import Settings


class Acted(NamedTuple):
    """What one request got: the settings it ran with and the actions (a tuple: a frozen
    dataclass costs ~2 us per request to build)."""

    model: str
    steps: int
    candidates: int
    deterministic: bool
    obs: np.ndarray
    result: Actions


class ActingCore:
    """The models, the limits and the batcher behind every transport."""

    def __init__(self, settings: Settings, registry: ModelRegistry, batcher: Batcher | None):
        self.settings, self.registry, self.batcher = settings, registry, batcher
        # Set by the SIGTERM handler (service.drain): readiness fails while the work in flight finishes.
        self.draining = False
        # Heavy calls (worker threads) run at most this many at once: cheap requests and
        # health checks keep a core while the heaviest allowed request runs.
        self.heavy = asyncio.Semaphore(settings.heavy_concurrency)
        if batcher is not None:
            batcher.heavy = self.heavy
        self.admitted = 0  # heavy requests waiting or computing (bounded by TRFP_MAX_QUEUED)

    def not_ready(self) -> str | None:
        """Why this replica should get no new work (draining, or no model loaded); None when ready."""
        if self.draining:
            return "shutting down: finishing the requests in flight"
        if not self.registry.models:
            return "no model is loaded"
        return None

    def authenticate(self, given: Credentials) -> None:
        """Refuse unless the configured key is given (X-API-Key, or Bearer), once; constant-time.

        Over HTTP the ASGI gate has checked it already, before the body was read; the core
        checks again, from the same ``service.auth.credentials``, so that every transport
        (gRPC too) gets the same rule.
        """
        expected = self.settings.api_key
        refused = None if expected is None else key_refusal(expected.get_secret_value(), given)
        if refused is not None:
            raise Unauthenticated(refused)

    def key_given(self, given: Credentials) -> bool:
        """Whether the request carries the configured key, or none is configured."""
        expected = self.settings.api_key
        return expected is None or key_refusal(expected.get_secret_value(), given) is None

    def find_model(self, name: str | None) -> tuple[str, OnnxPolicy]:
        """The named (or default) model; refused naming the loaded ones otherwise."""
        registry = self.registry
        # One read of the dict: a reload swaps it for a new one in another thread, and the
        # model found must be the one returned (a second read could miss a removed model).
        models = registry.models
        name = name or registry.default
        policy = models.get(name) if name is not None else None
        if policy is None:
            loaded = ", ".join(sorted(models)) or "none"
            raise UnknownModel(f"unknown model {shown(name)}; loaded: {loaded}")
        return name, policy

    def sampler_settings(
        self, policy: OnnxPolicy, steps: int | None, candidates: int | None, deterministic: bool, options: str = ""
    ) -> tuple[int, int]:
        """Steps and candidates of a request: the card's defaults filled in, limits and the
        step rule checked (the plan is made, or refused, by ``OnnxPolicy.plan``, which keeps
        it for the call); refusals name ``{options}steps`` and ``{options}candidates``."""
        steps = steps if steps is not None else policy.card.sampler.steps
        candidates = candidates if candidates is not None else policy.card.sampler.default_candidates
        if steps > self.settings.max_steps:
            raise OverLimit(f"steps must be at most {self.settings.max_steps}, got {shown(steps)}", f"{options}steps")
        if candidates > self.settings.max_candidates:
            raise OverLimit(
                f"candidates must be at most {self.settings.max_candidates}, got {shown(candidates)}",
                f"{options}candidates",
            )
        try:
            policy.plan(steps, deterministic)
        except ValueError as exc:  # the step rule has no plan for it: the message names the counts it takes
            raise InvalidInput(str(exc), f"{options}steps") from None
        return steps, candidates

    async def act(
        self,
        *,
        model: str | None,
        steps: int | None,
        candidates: int | None,
        deterministic: bool,
        seed: int | None,
        observations: Callable[[OnnxPolicy], np.ndarray],
        credentials: Credentials = Credentials(),
        disconnected: Callable[[], Awaitable[bool]] | None = None,
        field: str = "observations",
        options: str = "",
    ) -> Acted:
        """One request, in order: key, model, sampler settings, observations (decoded by the
        transport's ``observations(policy)``), the work limit, then the policy through the
        batcher under the request deadline. ``disconnected`` tells whether the client has
        gone (checked before heavy work starts); ``field`` names the observations in errors,
        and ``options`` + ``steps`` (or ``candidates``) the sampler options (``parameters.``
        in the OIP, ``query.`` for ``/act/raw``)."""
        self.authenticate(credentials)
        name, policy = self.find_model(model)
        steps, candidates = self.sampler_settings(policy, steps, candidates, deterministic, options)
        obs = observations(policy)
        work = call_work(policy, obs.shape[0], steps, candidates, deterministic)
        if work > self.settings.max_work:
            raise OverLimit(
                f"this request costs {work} actor evaluations (observations x candidates x evaluations per "
                f"candidate); the limit is {self.settings.max_work} (TRFP_MAX_WORK): send fewer observations, "
                "steps or candidates",
                (field, f"{options}steps", f"{options}candidates"),
            )
        if runs_inline(work, deterministic):
            # A small call runs on the event loop and returns at once: no disconnect check and
            # no deadline task for it (wait_for would cost a task and a loop turn).
            result = await self._compute(policy, obs, steps, candidates, deterministic, seed, work)
        else:
            # Load shedding: each admitted request holds its observations and noise until it
            # is answered, so the requests waiting for the heavy slot or a batch are bounded.
            if self.admitted >= self.settings.max_queued:
                raise Overloaded(
                    f"{self.admitted} requests are already waiting or computing (TRFP_MAX_QUEUED); "
                    f"retry in {RETRY_AFTER_S} s"
                )
            self.admitted += 1
            try:
                result = await asyncio.wait_for(
                    self._run(policy, obs, steps, candidates, deterministic, seed, work, disconnected),
                    self.settings.request_timeout_s,
                )
            except TimeoutError:
                raise DeadlineExceeded(
                    f"the request was still computing after {self.settings.request_timeout_s:g} s "
                    "(TRFP_REQUEST_TIMEOUT_S); send less work or retry later"
                ) from None
            finally:
                self.admitted -= 1
        check_outputs(policy, result, field, single=field == "observation")
        BATCH.observe(obs.shape[0])
        NFE.observe(result.nfe)
        return Acted(name, steps, candidates, deterministic, obs, result)

    async def _run(self, policy, obs, steps, candidates, deterministic, seed, work, disconnected) -> Actions:
        """A heavy call: refused if the client has gone, then computed."""
        if disconnected is not None and await disconnected():
            raise ClientGone("the client disconnected before its work started")
        return await self._compute(policy, obs, steps, candidates, deterministic, seed, work)

    async def _compute(self, policy, obs, steps, candidates, deterministic, seed, work) -> Actions:
        if self.batcher is not None:
            return await self.batcher.act(policy, obs, steps, candidates, deterministic, seed, work)
        u0, eps = policy.noise(obs.shape[0], steps, candidates, deterministic, seed)
        return await run_policy(policy, obs, u0, eps, steps, deterministic, heavy=self.heavy, work=work)


def check_outputs(policy: OnnxPolicy, result: Actions, field: str, single: bool) -> None:
    """Actions that are not finite or leave the box (extreme observations) are the client's
    to see, naming the observation, never a 200."""
    # NaN fails both comparisons, so one pass checks finiteness and the box (the box's
    # bounds are finite: the card refuses others).
    if result.actions.shape[0] == 1:
        # One row as Python floats (exact copies of the float32 values): ~2 us where the
        # numpy checks below cost ~6-10 us; a failure falls through to them for its row.
        row, q = result.actions[0].tolist(), float(result.q_values[0])
        if math.isfinite(q) and all(lo <= x <= hi for x, lo, hi in zip(row, policy.low.tolist(), policy.high.tolist())):
            return
    inside = (result.actions >= policy.low) & (result.actions <= policy.high)
    if inside.all() and np.isfinite(result.q_values).all():
        return
    bad = ~inside.all(axis=1) | ~np.isfinite(result.q_values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        where = field if single else f"{field}.{row}"
        raise InvalidInput(
            "the policy gives no finite action inside the bounds for this observation (values far outside "
            "what the model was trained on?)",
            where,
        )


def check_batch_size(settings: Settings, rows: int, field: str) -> None:
    """Refuse more observations than one request may carry (TRFP_MAX_BATCH)."""
    if rows > settings.max_batch:
        raise OverLimit(f"a batch holds at most {settings.max_batch} observations, got {rows}", field)


def check_width(policy: OnnxPolicy, width: int, field: str) -> None:
    """Refuse observations of another length than the model's ``obs_dim``."""
    if width != policy.card.obs_dim:
        message = f"model {policy.name} expects {policy.card.obs_dim} numbers per observation, got {width}"
        raise InvalidInput(message, field)
