"""A served TRFP policy behind one kept-alive connection: one class per transport.

``HttpPolicy`` (``/act`` in JSON or raw float32) and ``GrpcPolicy`` (Open Inference
Protocol ``ModelInfer``) share ``RemotePolicy``'s interface; ``remote_policy`` picks one
by name (``clients/eval.py --transport``). Needs only httpx and numpy (and grpcio for
gRPC)::

    with HttpPolicy("http://127.0.0.1:8000", model="Walker2d-v5", env=env) as policy:
        action = policy.predict(obs)
    with GrpcPolicy("127.0.0.1:8001", model="Walker2d-v5") as policy:
        action = policy.predict(obs)
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Any, ClassVar, Self

import httpx
import numpy as np

from clients.retry import Retry

# Answers that mean no replica computed anything (nginx with no live replica, a replica
# over its connection limit): sent again, as a refused connection is. Others never are.
RETRY_STATUSES = frozenset({502, 503})
# Transport failures after which the call may not have reached a replica's code, or its
# answer was lost (refused, reset, closed before the answer, timed out).
RETRY_ERRORS = (httpx.TimeoutException, httpx.NetworkError, httpx.RemoteProtocolError)


class RemotePolicyError(Exception):
    """The service could not be reached, refused the request, or does not fit the env."""


class _Unavailable(Exception):
    """A 502 or 503: raised inside a try so that it is retried like a refused connection."""

    def __init__(self, response: httpx.Response):
        self.response = response


def retryable_http(exc: Exception) -> str | None:
    """The kind of an HTTP failure worth sending again (see ``clients.retry``), else None."""
    if isinstance(exc, _Unavailable):
        return f"http {exc.response.status_code}"
    return type(exc).__name__ if isinstance(exc, RETRY_ERRORS) else None


class RemotePolicy(ABC):
    """Actions from a trfp policy service, whatever the transport; one connection (HTTP) or
    channel (gRPC), reused for every call.

    ``model=None`` uses the service's default model. ``steps``/``candidates``
    ``None`` use the service's defaults. When ``env`` (a Gymnasium env or vector env)
    is given, its observation and action sizes are checked against the model card.
    Client-side latencies of each call are kept in ``latencies_s``.

    A call that gets no answer (connection refused or reset, a timeout, HTTP 502/503, gRPC
    UNAVAILABLE: a replica died, restarted or is draining) is sent again up to ``retries``
    times, after ``backoff_s`` doubling up to ``max_backoff_s`` (``clients.retry``); every
    call is pure, so that is safe. Other answers (a 4xx, another gRPC status) never are.
    ``retries_made`` counts the retries by the failure that caused them.
    """

    transport: ClassVar[str]  # the name remote_policy and --transport know it by

    def __init__(
        self,
        url: str,
        model: str | None,
        steps: int | None,
        candidates: int | None,
        deterministic: bool,
        env: Any,
        retries: int,
        backoff_s: float,
        max_backoff_s: float,
    ):
        self.url = url.rstrip("/")
        self.steps, self.candidates, self.deterministic = steps, candidates, deterministic
        self.latencies_s: list[float] = []
        self.nfe: int | None = None  # as the service reported for the last call
        self.served: dict = {}  # steps, candidates and deterministic the service last used
        try:
            self.retry = Retry(retries, backoff_s, max_backoff_s)
        except ValueError as exc:
            raise RemotePolicyError(str(exc)) from None
        self.retries_made = self.retry.made
        self.card, self.model = self._connect(model)
        self.obs_dim, self.act_dim = int(self.card["obs_dim"]), int(self.card["act_dim"])
        if env is not None:
            self.check_env(env)

    @abstractmethod
    def _connect(self, model: str | None) -> tuple[dict, str]:
        """Open the connection; the model's card (or metadata) and name (``model``, or the
        service's default). Closes what it opened before it raises."""

    @abstractmethod
    def predict_batch(self, obs_batch: np.ndarray, seed: int | None = None) -> np.ndarray:
        """Actions for a batch [B, obs_dim] in one request."""

    @abstractmethod
    def close(self) -> None:
        """Close the connection."""

    def predict(self, obs: np.ndarray, seed: int | None = None) -> np.ndarray:
        """The action for one observation."""
        return self.predict_batch(np.asarray(obs, np.float32).reshape(1, -1), seed)[0]

    def check_env(self, env: Any) -> None:
        """Raise ``RemotePolicyError`` unless ``env``'s sizes match the model's."""
        obs_space = getattr(env, "single_observation_space", env.observation_space)
        act_space = getattr(env, "single_action_space", env.action_space)
        env_obs, env_act = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
        if (env_obs, env_act) != (self.obs_dim, self.act_dim):
            raise RemotePolicyError(
                f"model {self.model} (trained on {self.card.get('env_id')}) takes {self.obs_dim} observation "
                f"values and gives {self.act_dim} actions, but the env has {env_obs} and {env_act}"
            )

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


class GrpcPolicy(RemotePolicy):
    """``RemotePolicy`` over gRPC: ``url`` is the service's ``host:port`` (``TRFP_GRPC_PORT``)
    and each call is an Open Inference Protocol ``ModelInfer`` with raw float32 tensors
    (``clients.grpc_client``); ``api_key`` goes in the ``x-api-key`` metadata."""

    transport = "grpc"

    def __init__(
        self,
        url: str = "127.0.0.1:8001",
        model: str | None = None,
        steps: int | None = None,
        candidates: int | None = None,
        deterministic: bool = True,
        api_key: str | None = None,
        env: Any = None,
        timeout_s: float = 10.0,
        retries: int = 3,
        backoff_s: float = 0.1,
        max_backoff_s: float = 1.0,
    ):
        self._api_key, self._timeout_s = api_key, timeout_s
        super().__init__(url, model, steps, candidates, deterministic, env, retries, backoff_s, max_backoff_s)

    def _connect(self, model: str | None) -> tuple[dict, str]:
        from clients.grpc_client import OipGrpcClient, OipGrpcError

        if "://" in self.url and not self.url.startswith("grpc://"):
            raise RemotePolicyError(f"a gRPC target is host:port (TRFP_GRPC_PORT), got the URL {self.url}")
        self._grpc = OipGrpcClient(self.url, api_key=self._api_key, timeout_s=self._timeout_s, retry=self.retry)
        try:
            card = self._grpc.metadata(model)
        except OipGrpcError as exc:
            self._grpc.close()
            raise RemotePolicyError(str(exc)) from None
        return card, card["name"]

    def predict_batch(self, obs_batch: np.ndarray, seed: int | None = None) -> np.ndarray:
        """Actions for a batch [B, obs_dim] in one ``ModelInfer``."""
        from clients.grpc_client import OipGrpcError

        obs = np.asarray(obs_batch, np.float32).reshape(len(obs_batch), -1)
        started = time.perf_counter()
        try:
            actions, _, served = self._grpc.infer(
                self.model, obs, self.steps, self.candidates, self.deterministic, seed
            )
        except OipGrpcError as exc:
            raise RemotePolicyError(str(exc)) from None
        self.latencies_s.append(time.perf_counter() - started)
        self.nfe = served.pop("nfe")
        self.served = served | {"deterministic": self.deterministic}
        return actions

    def close(self) -> None:
        """Close the gRPC channel."""
        self._grpc.close()


class HttpPolicy(RemotePolicy):
    """``RemotePolicy`` over HTTP: ``url`` is the service's base URL, ``api_key`` goes in
    ``X-API-Key``. ``encoding="raw"`` sends and receives little-endian float32
    (``POST /act/raw``) instead of JSON (``POST /act``)."""

    transport = "http"

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        model: str | None = None,
        steps: int | None = None,
        candidates: int | None = None,
        deterministic: bool = True,
        api_key: str | None = None,
        env: Any = None,
        timeout_s: float = 10.0,
        encoding: str = "json",
        retries: int = 3,
        backoff_s: float = 0.1,
        max_backoff_s: float = 1.0,
    ):
        if encoding not in ("json", "raw"):
            raise RemotePolicyError(f"encoding must be 'json' or 'raw', got {encoding!r}")
        self.encoding = encoding
        self._api_key, self._timeout_s = api_key, timeout_s
        super().__init__(url, model, steps, candidates, deterministic, env, retries, backoff_s, max_backoff_s)

    def _connect(self, model: str | None) -> tuple[dict, str]:
        headers = {"x-api-key": self._api_key} if self._api_key else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=self._timeout_s)
        try:
            if model is None:
                model = self._get("/models")["default"]
                if model is None:
                    raise RemotePolicyError(f"the service at {self.url} has no model loaded")
            card = self._get(f"/models/{model}")
        except BaseException:
            self._http.close()
            raise
        return card, model

    def predict(self, obs: np.ndarray, seed: int | None = None) -> np.ndarray:
        """The action for one observation (JSON: ``observation``, the one-row form)."""
        if self.encoding == "raw":
            return super().predict(obs, seed)
        body = self._act({"observation": np.asarray(obs, np.float64).ravel().tolist()}, seed)
        return np.asarray(body["action"], np.float32)

    def predict_batch(self, obs_batch: np.ndarray, seed: int | None = None) -> np.ndarray:
        """Actions for a batch [B, obs_dim] in one request."""
        if self.encoding == "raw":
            return self._act_raw(np.asarray(obs_batch, np.float32).reshape(len(obs_batch), -1), seed)
        rows = np.asarray(obs_batch, np.float64).reshape(len(obs_batch), -1).tolist()
        return np.asarray(self._act({"observations": rows}, seed)["actions"], np.float32)

    def close(self) -> None:
        """Close the HTTP connection."""
        self._http.close()

    def _act(self, body: dict, seed: int | None) -> dict:
        body["model"] = self.model
        body["deterministic"] = self.deterministic
        for key, value in (("steps", self.steps), ("candidates", self.candidates), ("seed", seed)):
            if value is not None:
                body[key] = value
        started = time.perf_counter()
        reply = self._request("POST", "/act", json=body)
        self.latencies_s.append(time.perf_counter() - started)
        self.nfe = reply.get("nfe")
        self.served = {k: reply.get(k) for k in ("steps", "candidates", "deterministic")}
        return reply

    def _act_raw(self, obs: np.ndarray, seed: int | None) -> np.ndarray:
        params = {"model": self.model, "deterministic": str(self.deterministic).lower()}
        for key, value in (("steps", self.steps), ("candidates", self.candidates), ("seed", seed)):
            if value is not None:
                params[key] = value
        headers = {"content-type": "application/octet-stream", "x-trfp-shape": f"{obs.shape[0]},{obs.shape[1]}"}
        started = time.perf_counter()
        response = self._send("POST", "/act/raw", params=params, content=obs.astype("<f4").tobytes(), headers=headers)
        self.latencies_s.append(time.perf_counter() - started)
        if response.status_code != 200 or response.headers.get("content-type") != "application/octet-stream":
            self._reply(response, "/act/raw")  # raises with the service's message
        rows, act_dim = (int(v) for v in response.headers["x-trfp-shape"].split(","))
        self.nfe = int(response.headers["x-trfp-nfe"])
        self.served = {
            "steps": int(response.headers["x-trfp-steps"]),
            "candidates": int(response.headers["x-trfp-candidates"]),
            "deterministic": self.deterministic,
        }
        return np.frombuffer(response.content, "<f4")[: rows * act_dim].reshape(rows, act_dim).astype(np.float32)

    def _get(self, path: str) -> dict:
        return self._request("GET", path)

    def _request(self, method: str, path: str, **kwargs) -> dict:
        return self._reply(self._send(method, path, **kwargs), path)

    def _send(self, method: str, path: str, **kwargs) -> httpx.Response:
        def send() -> httpx.Response:
            response = self._http.request(method, path, **kwargs)
            if response.status_code in RETRY_STATUSES:
                raise _Unavailable(response)
            return response

        try:
            return self.retry.call(send, retryable_http)
        except _Unavailable as exc:  # out of retries: the caller reports the answer
            return exc.response
        except httpx.ConnectError:
            raise RemotePolicyError(f"cannot reach the policy service at {self.url} (is it running?)") from None
        except httpx.TimeoutException:
            raise RemotePolicyError(f"the policy service at {self.url} did not answer in time") from None
        except httpx.HTTPError as exc:
            raise RemotePolicyError(f"request to {self.url}{path} failed: {exc}") from None

    def _reply(self, response: httpx.Response, path: str) -> dict:
        """The JSON body of a 200; else ``RemotePolicyError`` with the service's message."""
        try:
            body = response.json()
        except ValueError:
            body = None
        if response.status_code == 200 and isinstance(body, dict):
            return body
        message = body.get("error") if isinstance(body, dict) else None
        if response.status_code == 401:
            raise RemotePolicyError(f"the service refused the API key (401): {message or 'unauthorized'}")
        if message is None:
            raise RemotePolicyError(
                f"{self.url}{path} answered {response.status_code} and is not a trfp policy service (wrong URL?)"
            )
        raise RemotePolicyError(f"{self.url}{path} answered {response.status_code}: {message}")


# --transport's names, and the class each makes
TRANSPORTS: dict[str, type[RemotePolicy]] = {cls.transport: cls for cls in (HttpPolicy, GrpcPolicy)}


def remote_policy(url: str, transport: str = "http", **options: Any) -> RemotePolicy:
    """The ``RemotePolicy`` of ``transport`` (``"http"`` or ``"grpc"``, as ``--transport``
    names them) for ``url``; ``options`` are that class's keyword arguments."""
    try:
        cls = TRANSPORTS[transport]
    except KeyError:
        names = " or ".join(map(repr, TRANSPORTS))
        raise RemotePolicyError(f"transport must be {names}, got {transport!r}") from None
    return cls(url, **options)
