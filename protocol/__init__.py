"""The Open Inference Protocol v2 over gRPC: the wire contract of the service and its clients.

``grpc_predict_v2.proto`` is the source (the protocol's own field numbers, so Triton's and
KServe's clients work unchanged); ``grpc_predict_v2.binpb`` is its compiled descriptor set
(``make proto``). The message classes are built from it in a private descriptor pool, so
this module needs only ``protobuf`` (no generated code pinned to one protobuf release) and
lives beside ``tritonclient``'s own ``inference.*`` messages in one process.

Usage: ``from protocol import oip; oip.ModelInferRequest(model_name=...)``;
``oip.METHODS`` maps each RPC name to its (request, response) classes.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PROTO = Path(__file__).resolve().parent / "grpc_predict_v2.proto"
DESCRIPTOR_SET = PROTO.with_suffix(".binpb")
SERVICE_NAME = "inference.GRPCInferenceService"


def load_messages(descriptor_set: Path = DESCRIPTOR_SET) -> SimpleNamespace:
    """Every message class of the service (by its short name) and ``METHODS``: RPC name ->
    (request class, response class), built in a descriptor pool of their own."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(descriptor_set.read_bytes()).file:
        pool.Add(file)
    service = pool.FindServiceByName(SERVICE_NAME)
    methods = {
        m.name: (message_factory.GetMessageClass(m.input_type), message_factory.GetMessageClass(m.output_type))
        for m in service.methods
    }
    classes = {cls.DESCRIPTOR.name: cls for pair in methods.values() for cls in pair}
    file = service.file
    for name in ("InferParameter", "InferTensorContents"):
        classes[name] = message_factory.GetMessageClass(file.message_types_by_name[name])
    return SimpleNamespace(**classes, METHODS=methods)


oip = load_messages()


def method_path(name: str) -> str:
    """The HTTP/2 path of an RPC, e.g. ``/inference.GRPCInferenceService/ModelInfer``."""
    return f"/{SERVICE_NAME}/{name}"
