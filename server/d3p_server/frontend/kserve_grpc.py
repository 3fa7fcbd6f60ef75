"""``inference.GRPCInferenceService`` (the Open Inference Protocol's gRPC service) over ``PolicyService``.

Registered, like ``d3p.v1``, with raw-bytes request handlers: an undecodable body is a counted
INVALID_ARGUMENT. The messages are ``d3p.kserve.v2``'s, field for field the protocol's own
(proto/d3p/kserve/v2/inference.proto says why they carry another package name).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import grpc
from google.protobuf.message import Message

from d3p.kserve.v2 import inference_pb2 as kpb

from ..wire.errors import InvalidArgument, NotFound, ServerError
from ..wire.logutil import RateLimitedLog
from ..wire.messages import EngineRequest
from . import kserve
from .convert import parse
from .grpc_service import abort, serialize
from .service import Answer, PolicyService

log = logging.getLogger("d3p.kserve")
SERVICE = "inference.GRPCInferenceService"  # the protocol's name, whatever package our messages have
TRANSPORT = "kserve_grpc"  # the transport label of d3p_requests_total


def _parameter(p: kpb.InferParameter) -> Any:
    kind = p.WhichOneof("parameter_choice")
    return None if kind is None else getattr(p, kind)


def _set_parameter(p: kpb.InferParameter, value: Any) -> None:
    if isinstance(value, bool):
        p.bool_param = value
    elif isinstance(value, int):
        p.int64_param = value
    elif isinstance(value, float):
        p.double_param = value
    else:
        p.string_param = str(value)


def _contents(t: kpb.ModelInferRequest.InferInputTensor) -> list[float]:
    c = t.contents
    return list(c.fp32_contents) if t.datatype == "FP32" else list(c.fp64_contents)


def _inputs(request: kpb.ModelInferRequest) -> list[kserve.InputTensor]:
    raw = request.raw_input_contents
    if raw and len(raw) != len(request.inputs):
        raise InvalidArgument("raw_input_contents", f"{len(raw)} raw tensors for {len(request.inputs)} inputs")
    out = []
    for i, t in enumerate(request.inputs):
        if raw:
            out.append(kserve.InputTensor(t.name, t.datatype, list(t.shape), raw=raw[i]))
        else:
            out.append(kserve.InputTensor(t.name, t.datatype, list(t.shape), values=_contents(t)))
    return out


class InferenceServicer:
    """The protocol's six methods. ``ready()`` is the server's readiness (warm, not draining)."""

    def __init__(self, service: PolicyService, ready: Callable[[], bool], version: str):
        self.service = service
        self.ready = ready
        self.version = version
        self.metrics = service.metrics
        self.limited = RateLimitedLog(log)

    def _parse(self, message_type: type[Message], data: bytes) -> Any:
        return parse(message_type, data, TRANSPORT, self.metrics, self.limited)

    async def ServerLive(self, request: bytes, context):  # noqa: N802 (gRPC method names)
        return kpb.ServerLiveResponse(live=True)

    async def ServerReady(self, request: bytes, context):  # noqa: N802
        return kpb.ServerReadyResponse(ready=self.ready())

    async def ModelReady(self, request: bytes, context):  # noqa: N802
        try:
            r = self._parse(kpb.ModelReadyRequest, request)
            kserve.model(self.service, r.name, r.version)
        except (InvalidArgument, NotFound) as e:
            await abort(context, e)
        return kpb.ModelReadyResponse(ready=self.ready())

    async def ServerMetadata(self, request: bytes, context):  # noqa: N802
        return kpb.ServerMetadataResponse(name=kserve.SERVER_NAME, version=self.version, extensions=[])

    async def ModelMetadata(self, request: bytes, context):  # noqa: N802
        try:
            r = self._parse(kpb.ModelMetadataRequest, request)
            m = kserve.metadata(kserve.model(self.service, r.name, r.version))
        except (InvalidArgument, NotFound) as e:
            await abort(context, e)
        return kpb.ModelMetadataResponse(
            name=m["name"],
            versions=m["versions"],
            platform=m["platform"],
            inputs=[kpb.ModelMetadataResponse.TensorMetadata(**t) for t in m["inputs"]],
            outputs=[kpb.ModelMetadataResponse.TensorMetadata(**t) for t in m["outputs"]],
            properties=m["properties"],
        )

    async def ModelInfer(self, data: bytes, context):  # noqa: N802
        try:
            return await self._infer(data, context)
        except ServerError as error:
            await abort(context, error)
            raise AssertionError("unreachable") from None  # context.abort raises

    async def _infer(self, data: bytes, context: grpc.aio.ServicerContext) -> kpb.ModelInferResponse:
        parsed: dict[str, Any] = {}

        async def decode(answer: Answer) -> tuple[EngineRequest, float | None]:
            request = self._parse(kpb.ModelInferRequest, data)
            f = kserve.model(self.service, request.model_name, request.model_version)
            params = {k: _parameter(v) for k, v in request.parameters.items()}
            opts, timeout_s = kserve.options(params, request.id)
            opts.policy = f.name
            answer.options = opts
            req, batched = kserve.engine_request(self.service, f, _inputs(request), opts)
            requested = [o.name for o in request.outputs]
            kserve.check_outputs(requested)  # before the work, not after it
            remaining = context.time_remaining()
            if timeout_s is not None:
                remaining = timeout_s if remaining is None else min(remaining, timeout_s)
            parsed.update(name=f.name, id=request.id, batched=batched, requested=requested)
            return req, remaining

        result = await self.service.call(TRANSPORT, decode, size=len(data))
        outputs = kserve.outputs(result, parsed["batched"], parsed["requested"])
        response = kpb.ModelInferResponse(model_name=parsed["name"], model_version=kserve.MODEL_VERSION, id=parsed["id"])
        for k, v in kserve.response_parameters(result).items():
            _set_parameter(response.parameters[k], v)
        for o in outputs:
            response.outputs.add(name=o.name, datatype=o.datatype, shape=o.shape)
            response.raw_output_contents.append(o.array.tobytes())
        return response


def add_to_server(servicer: InferenceServicer, server: grpc.aio.Server) -> None:
    names = ("ServerLive", "ServerReady", "ModelReady", "ServerMetadata", "ModelMetadata", "ModelInfer")
    handlers = {n: grpc.unary_unary_rpc_method_handler(getattr(servicer, n), response_serializer=serialize) for n in names}
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
