"""The Open Inference Protocol v2 over gRPC, as a client: one channel, raw float32 tensors.

``GrpcPolicy`` uses it; it needs only grpcio, protobuf and numpy::

    with OipGrpcClient("127.0.0.1:8001") as client:
        meta = client.metadata("Walker2d-v5")
        actions, q_values, served = client.infer("Walker2d-v5", obs, steps=1)
"""

from __future__ import annotations

import grpc
import numpy as np

from clients.retry import Retry
from protocol import method_path, oip


class OipGrpcError(Exception):
    """The service could not be reached or refused the call (its status and details)."""


def reconnect_options(retry: Retry) -> list[tuple[str, int]]:
    """Channel options that reconnect on the retries' schedule.

    gRPC waits 1 s, then up to 120 s, before it reconnects a channel whose server went away,
    failing calls fast meanwhile: retries would find it still waiting.
    """
    backoff_ms = max(1, int(retry.backoff_s * 1000))
    return [
        ("grpc.initial_reconnect_backoff_ms", backoff_ms),
        ("grpc.min_reconnect_backoff_ms", backoff_ms),
        ("grpc.max_reconnect_backoff_ms", max(backoff_ms, int(retry.max_backoff_s * 1000))),
    ]


def retryable_grpc(exc: Exception) -> str | None:
    """``"UNAVAILABLE"`` for a call worth sending again, else None (any other status is final)."""
    if isinstance(exc, grpc.RpcError) and exc.code() == grpc.StatusCode.UNAVAILABLE:
        return "UNAVAILABLE"
    return None


class OipGrpcClient:
    """Calls of ``inference.GRPCInferenceService`` over one channel, reused for every call.

    ``target`` is ``host:port`` (a ``grpc://`` prefix is dropped); ``api_key`` goes in the
    ``x-api-key`` metadata of every call. A call answered UNAVAILABLE (the server cannot be
    reached, or is going away) is sent again as ``retry`` says (default ``Retry()``; every
    call here is pure); any other status is final.
    """

    def __init__(self, target: str, api_key: str | None = None, timeout_s: float = 10.0, retry: Retry | None = None):
        self.target = target.removeprefix("grpc://").rstrip("/")
        self.timeout_s = timeout_s
        self.retry = retry if retry is not None else Retry()
        self._metadata = (("x-api-key", api_key),) if api_key else None
        self._channel = grpc.insecure_channel(self.target, options=reconnect_options(self.retry))
        self._calls = {
            name: self._channel.unary_unary(
                method_path(name),
                request_serializer=request_type.SerializeToString,
                response_deserializer=response_type.FromString,
            )
            for name, (request_type, response_type) in oip.METHODS.items()
        }

    def live(self) -> bool:
        """Whether the server answers ServerLive."""
        return self._call("ServerLive", oip.ServerLiveRequest()).live

    def metadata(self, model: str | None = None) -> dict:
        """Name, observation and action sizes of ``model`` (None: the service's default)."""
        reply = self._call("ModelMetadata", oip.ModelMetadataRequest(name=model or ""))
        inputs = {t.name: list(t.shape) for t in reply.inputs}
        outputs = {t.name: list(t.shape) for t in reply.outputs}
        return {"name": reply.name, "obs_dim": inputs["observation"][-1], "act_dim": outputs["action"][-1]}

    def infer(
        self,
        model: str,
        obs: np.ndarray,
        steps: int | None = None,
        candidates: int | None = None,
        deterministic: bool = True,
        seed: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray, dict]:
        """Actions [B, act_dim] and critic values [B] for ``obs`` [B, obs_dim], and the
        steps, candidates and NFE the service used."""
        obs = np.ascontiguousarray(obs, dtype="<f4")
        request = oip.ModelInferRequest(model_name=model, raw_input_contents=[obs.tobytes()])
        request.inputs.add(name="observation", datatype="FP32", shape=list(obs.shape))
        request.parameters["deterministic"].bool_param = deterministic
        for key, value in (("steps", steps), ("candidates", candidates), ("seed", seed)):
            if value is not None:
                request.parameters[key].int64_param = int(value)
        reply = self._call("ModelInfer", request)
        tensors = {
            out.name: np.frombuffer(raw, "<f4").reshape(list(out.shape))
            for out, raw in zip(reply.outputs, reply.raw_output_contents)
        }
        served = {key: int(reply.parameters[key].int64_param) for key in ("steps", "candidates", "nfe")}
        return tensors["action"].astype(np.float32), tensors["q_value"].astype(np.float32), served

    def close(self) -> None:
        """Close the channel."""
        self._channel.close()

    def __enter__(self) -> OipGrpcClient:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def _call(self, name: str, request):
        def send():
            return self._calls[name](request, timeout=self.timeout_s, metadata=self._metadata)

        try:
            return self.retry.call(send, retryable_grpc)
        except grpc.RpcError as exc:
            code, details = exc.code(), exc.details()
            if code == grpc.StatusCode.UNAVAILABLE:
                raise OipGrpcError(
                    f"cannot reach the gRPC service at {self.target} (is it running? {details})"
                ) from None
            if code == grpc.StatusCode.DEADLINE_EXCEEDED:
                raise OipGrpcError(f"the gRPC service at {self.target} did not answer in time: {details}") from None
            if code == grpc.StatusCode.UNIMPLEMENTED:
                raise OipGrpcError(f"{self.target} does not serve the Open Inference Protocol ({details})") from None
            raise OipGrpcError(f"{self.target} {name} answered {code.name}: {details}") from None
