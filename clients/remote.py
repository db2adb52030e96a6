"""``RemotePolicy``: a served TRFP policy behind one keep-alive HTTP connection.

Needs only httpx and numpy (and grpcio for gRPC)::

    with RemotePolicy("http://127.0.0.1:8000", model="Walker2d-v5", env=env) as policy:
        action = policy.predict(obs)
    with RemotePolicy("127.0.0.1:8001", transport="grpc", model="Walker2d-v5") as policy:
        action = policy.predict(obs)
"""

from __future__ import annotations

import time
from typing import Any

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


class RemotePolicy:
    """Actions from a trfp policy service; one HTTP connection, reused for every call.

    ``model=None`` uses the service's default model. ``steps``/``candidates``
    ``None`` use the service's defaults. When ``env`` (a Gymnasium env or vector env)
    is given, its observation and action sizes are checked against the model card.
    Client-side latencies of each call are kept in ``latencies_s``. ``encoding="raw"``
    sends and receives little-endian float32 (``POST /act/raw``) instead of JSON.
    ``transport="grpc"``: ``url`` is the gRPC ``host:port`` (``TRFP_GRPC_PORT``) and each
    call is an Open Inference Protocol ``ModelInfer`` with raw float32 tensors.

    A call that gets no answer (connection refused or reset, a timeout, HTTP 502/503, gRPC
    UNAVAILABLE: a replica died, restarted or is draining) is sent again up to ``retries``
    times, after ``backoff_s`` doubling up to ``max_backoff_s`` (``clients.retry``); every
    call is pure, so that is safe. Other answers (a 4xx, another gRPC status) never are.
    ``retries_made`` counts the retries by the failure that caused them.
    """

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
        transport: str = "http",
        retries: int = 3,
        backoff_s: float = 0.1,
        max_backoff_s: float = 1.0,
    ):
        if encoding not in ("json", "raw"):
            raise RemotePolicyError(f"encoding must be 'json' or 'raw', got {encoding!r}")
        if transport not in ("http", "grpc"):
            raise RemotePolicyError(f"transport must be 'http' or 'grpc', got {transport!r}")
        self.encoding, self.transport = encoding, transport
        self.url = url.rstrip("/")
        self.steps, self.candidates, self.deterministic = steps, candidates, deterministic
        self.latencies_s: list[float] = []
        self.nfe: int | None = None  # as the service reported for the last call
        self.served: dict = {}  # steps, candidates and deterministic the service last used
        self._grpc = self._http = None
        try:
            self.retry = Retry(retries, backoff_s, max_backoff_s)
        except ValueError as exc:
            raise RemotePolicyError(str(exc)) from None
        self.retries_made = self.retry.made
        if transport == "grpc":
            self._connect_grpc(model, api_key, timeout_s)
        else:
            headers = {"x-api-key": api_key} if api_key else {}
            self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)
            self._connect_http(model)
        self.obs_dim, self.act_dim = int(self.card["obs_dim"]), int(self.card["act_dim"])
        if env is not None:
            self.check_env(env)

    def _connect_grpc(self, model: str | None, api_key: str | None, timeout_s: float) -> None:
        from clients.grpc_client import OipGrpcClient, OipGrpcError

        if "://" in self.url and not self.url.startswith("grpc://"):
            raise RemotePolicyError(f"a gRPC target is host:port (TRFP_GRPC_PORT), got the URL {self.url}")
        self._grpc = OipGrpcClient(self.url, api_key=api_key, timeout_s=timeout_s, retry=self.retry)
        try:
            self.card = self._grpc.metadata(model)
        except OipGrpcError as exc:
            self._grpc.close()
            raise RemotePolicyError(str(exc)) from None
        self.model = self.card["name"]

    def _connect_http(self, model: str | None) -> None:
        try:
            if model is None:
                model = self._get("/models")["default"]
                if model is None:
                    raise RemotePolicyError(f"the service at {self.url} has no model loaded")
            self.card: dict = self._get(f"/models/{model}")
        except BaseException:
            self._http.close()
            raise
        self.model = model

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

    def predict(self, obs: np.ndarray, seed: int | None = None) -> np.ndarray:
        """The action for one observation."""
        if self.transport == "grpc":
            return self._infer_grpc(np.asarray(obs, np.float32).reshape(1, -1), seed)[0]
        if self.encoding == "raw":
            return self._act_raw(np.asarray(obs, np.float32).reshape(1, -1), seed)[0]
        body = self._act({"observation": np.asarray(obs, np.float64).ravel().tolist()}, seed)
        return np.asarray(body["action"], np.float32)

    def predict_batch(self, obs_batch: np.ndarray, seed: int | None = None) -> np.ndarray:
        """Actions for a batch [B, obs_dim] in one request."""
        if self.transport == "grpc":
            return self._infer_grpc(np.asarray(obs_batch, np.float32).reshape(len(obs_batch), -1), seed)
        if self.encoding == "raw":
            return self._act_raw(np.asarray(obs_batch, np.float32).reshape(len(obs_batch), -1), seed)
        rows = np.asarray(obs_batch, np.float64).reshape(len(obs_batch), -1).tolist()
        return np.asarray(self._act({"observations": rows}, seed)["actions"], np.float32)

    def close(self) -> None:
        """Close the connection (HTTP or gRPC channel)."""
        (self._grpc or self._http).close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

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

    def _infer_grpc(self, obs: np.ndarray, seed: int | None) -> np.ndarray:
        from clients.grpc_client import OipGrpcError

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
