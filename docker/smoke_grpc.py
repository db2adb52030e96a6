"""The smoke test's gRPC part: ModelInfer through the balancer reaches every replica.

    python docker/smoke_grpc.py HOST:PORT API_KEY [REQUESTS]

Exits 1 (one line saying why) unless every call answers actions, at least two replicas
answer (``x-trfp-instance`` trailing metadata), and a call without the key is refused
UNAUTHENTICATED.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import grpc  # noqa: E402
import numpy as np  # noqa: E402

from protocol import method_path, oip  # noqa: E402


def main(target: str, key: str, requests: int) -> int:
    """Send the calls; 0 if all is as expected."""
    request_type, response_type = oip.METHODS["ModelInfer"]
    request = oip.ModelInferRequest(model_name="InvertedPendulum-v5")
    request.inputs.add(name="observation", datatype="FP32", shape=[1, 4])
    request.raw_input_contents.append(np.array([0, 0.1, 0, -0.1], "<f4").tobytes())
    request.parameters["steps"].int64_param = 1
    instances: Counter[str] = Counter()
    with grpc.insecure_channel(target) as channel:
        infer = channel.unary_unary(
            method_path("ModelInfer"),
            request_serializer=request_type.SerializeToString,
            response_deserializer=response_type.FromString,
        )
        for seed in range(requests):
            request.parameters["seed"].int64_param = seed
            try:
                reply, call = infer.with_call(request, metadata=(("x-api-key", key),), timeout=10)
            except grpc.RpcError as exc:
                print(f"smoke: FAIL: gRPC ModelInfer answered {exc.code().name}: {exc.details()}", file=sys.stderr)
                return 1
            if [o.name for o in reply.outputs] != ["action", "q_value"]:
                print(f"smoke: FAIL: gRPC ModelInfer answered {reply}", file=sys.stderr)
                return 1
            instances[dict(call.trailing_metadata()).get("x-trfp-instance", "?")] += 1
        print(f"smoke: {requests} gRPC ModelInfer calls answered by {len(instances)} replicas: {dict(instances)}")
        if len(instances) < 2:
            print("smoke: FAIL: expected both replicas to answer gRPC calls", file=sys.stderr)
            return 1
        try:
            infer(request, timeout=10)
            code = grpc.StatusCode.OK
        except grpc.RpcError as exc:
            code = exc.code()
        if code != grpc.StatusCode.UNAUTHENTICATED:
            print(f"smoke: FAIL: gRPC ModelInfer without the key answered {code.name}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 40))
