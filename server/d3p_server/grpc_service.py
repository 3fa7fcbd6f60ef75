"""The gRPC servicer: converts messages and calls ``PolicyService``; no model code here.

Methods are registered with raw-bytes request handlers (``add_to_server``) rather than the
generated ones, so an undecodable body is this servicer's INVALID_ARGUMENT with one rate-limited log
line, not gRPC's UNKNOWN with a traceback per call.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import grpc
from google.protobuf.message import DecodeError, Message

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb

from .engine import ChunkResult
from .errors import OUTCOMES, InvalidArgument, NotFound, Overloaded, ServerError, outcome_of, public_message
from .logutil import RateLimitedLog
from .service import Options, PolicyService

log = logging.getLogger("d3p.grpc")
SERVICE = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
MAX_MESSAGE = 1000  # characters of a status message: well under gRPC's 16 KB metadata limit

MODE_NAMES = {pb.MODE_UNSPECIFIED: "", pb.MODE_D3P: "d3p", pb.MODE_FIXED: "fixed"}
MODE_ENUMS = {"d3p": pb.MODE_D3P, "fixed": pb.MODE_FIXED}
DTYPES = {"float32": pb.DTYPE_FLOAT32, "float64": pb.DTYPE_FLOAT64}


def options_from_pb(o: pb.ActOptions) -> Options:
    if o.mode not in MODE_NAMES:
        raise InvalidArgument("options.mode", f"unknown mode enum {o.mode}")
    return Options(
        policy=o.policy,
        mode=MODE_NAMES[o.mode],
        steps=o.steps,
        max_nfe=o.max_nfe,
        min_nfe=o.min_nfe,
        seed=o.seed if o.HasField("seed") else None,
        request_id=o.request_id,
    )


def observation_from_pb(tensors, shapes: dict[str, list[int]] | None = None) -> dict:
    """Decode the observation tensors. With ``shapes`` (the policy's spec), an unknown key or a
    shape other than the spec's is refused before any bytes are touched."""
    obs = {}
    for t in tensors:
        where = codec.tensor_field(t.name)
        if t.name in obs:
            raise InvalidArgument(where, "given twice")
        expected = None
        if shapes is not None:
            if t.name not in shapes:
                raise InvalidArgument(where, f"unknown key; the policy takes {list(shapes)}")
            expected = tuple(shapes[t.name])
        try:
            obs[t.name] = codec.decode(t, expected_shape=expected)
        except codec.TensorDecodeError as e:
            raise InvalidArgument(e.field, e.reason) from None
    return obs


def parse(message_type: type[Message], data: bytes, transport: str, metrics=None, limited: RateLimitedLog | None = None) -> Any:
    """Bytes → a message of ``message_type``, or InvalidArgument (counted, and logged through
    ``limited``: one line per interval however many arrive)."""
    msg = message_type()
    try:
        msg.ParseFromString(data)
    except (DecodeError, RuntimeWarning, ValueError) as e:
        if metrics is not None:
            metrics.undecodable.labels(transport=transport).inc()
        if limited is not None:
            limited.warning(
                f"undecodable:{transport}", f"{transport}: refused a body that is not a {message_type.DESCRIPTOR.full_name}: {e}"
            )
        raise InvalidArgument("request", f"body is not a serialized {message_type.DESCRIPTOR.full_name}") from None
    return msg


def response_to_pb(r: ChunkResult) -> pb.ActResponse:
    return pb.ActResponse(
        actions=codec.encode("actions", r.actions.astype("float32")),
        nfe=r.nfe,
        levels=r.levels,
        timing=pb.Timing(queue_ms=r.queue_ms, compute_ms=r.compute_ms, total_ms=r.total_ms),
        policy=r.policy,
        checkpoint_digest=r.checkpoint_digest,
        request_id=r.request_id,
        act_steps=r.act_steps,
        mode=MODE_ENUMS[r.mode],
    )


def info_to_pb(i: dict) -> pb.PolicyInfo:
    def spec(d: dict) -> pb.TensorSpec:
        return pb.TensorSpec(name=d["name"], shape=d["shape"], dtype=DTYPES[d["dtype"]])

    return pb.PolicyInfo(
        name=i["name"],
        task=i["task"],
        observation=[spec(o) for o in i["observation"]],
        action=spec(i["action"]),
        act_steps=i["act_steps"],
        num_levels=i["num_levels"],
        has_adaptor=i["has_adaptor"],
        adaptor_trained=i["adaptor_trained"],
        default_mode=MODE_ENUMS[i["default_mode"]],
        checkpoint_digest=i["checkpoint_digest"],
        description=i["description"],
        is_default=i["is_default"],
    )


class PolicyServicer:
    """``d3p.v1.PolicyService`` over ``PolicyService``. Register it with ``add_to_server``."""

    def __init__(self, service: PolicyService, max_request_bytes: int):
        self.service = service
        self.max_request_bytes = max_request_bytes
        self.metrics = service.engine.metrics
        self.limited = RateLimitedLog(log)

    async def _act(self, data: bytes, context: grpc.aio.ServicerContext) -> pb.ActResponse:
        opts: Options | None = None
        error: BaseException | None = None
        try:
            if len(data) > self.max_request_bytes:
                raise InvalidArgument("request", f"{len(data)} bytes exceeds the limit of {self.max_request_bytes}")
            self.service.shed()
            request = parse(pb.ActRequest, data, "grpc", self.metrics, self.limited)
            opts = options_from_pb(request.options)
            spec = self.service.runner(opts.policy).policy.spec
            obs = observation_from_pb(request.observation, spec.obs_shapes)
            result = await self.service.act(obs, opts, timeout_s=context.time_remaining())
            return response_to_pb(result)
        except (ServerError, asyncio.CancelledError) as e:
            error = e
        except Exception as e:  # a bug must still be a clean INTERNAL, counted
            log.exception("Act failed")
            error = e
        finally:
            policy, mode = self.service.labels(opts)
            self.metrics.count("grpc", policy, mode, outcome_of(error))
        if isinstance(error, asyncio.CancelledError):
            raise error
        assert error is not None
        if isinstance(error, Overloaded):
            context.set_trailing_metadata((("retry-after-ms", str(int(error.retry_after_s * 1000))),))
        await abort(context, error)
        raise AssertionError("unreachable")  # context.abort raises

    async def Act(self, request: bytes, context):  # noqa: N802 (gRPC method names)
        return await self._act(request, context)

    async def StreamAct(self, request_iterator, context):  # noqa: N802
        # Responses in request order: one in flight per stream, as a control loop runs.
        async for request in request_iterator:
            yield await self._act(request, context)

    async def GetPolicyInfo(self, request: bytes, context):  # noqa: N802
        try:
            return info_to_pb(self.service.info(parse(pb.GetPolicyInfoRequest, request, "grpc", self.metrics, self.limited).policy))
        except (InvalidArgument, NotFound) as e:
            await abort(context, e)

    async def ListPolicies(self, request: bytes, context):  # noqa: N802
        try:
            parse(pb.ListPoliciesRequest, request, "grpc", self.metrics, self.limited)
        except InvalidArgument as e:
            await abort(context, e)
        return pb.ListPoliciesResponse(policies=[info_to_pb(i) for i in self.service.list()])


async def abort(context: grpc.aio.ServicerContext, error: BaseException) -> None:
    """End the call with the error's gRPC code (from ``errors.OUTCOMES``) and a bounded message."""
    code = grpc.StatusCode[OUTCOMES[outcome_of(error)].grpc]
    await context.abort(code, codec.clip(public_message(error), MAX_MESSAGE))


def _serialize(message: Message) -> bytes:
    return message.SerializeToString()


def add_to_server(servicer: PolicyServicer, server: grpc.aio.Server) -> None:
    """Register the four methods with raw-bytes requests (the servicer parses them itself)."""
    handlers = {
        "Act": grpc.unary_unary_rpc_method_handler(servicer.Act, response_serializer=_serialize),
        "StreamAct": grpc.stream_stream_rpc_method_handler(servicer.StreamAct, response_serializer=_serialize),
        "GetPolicyInfo": grpc.unary_unary_rpc_method_handler(servicer.GetPolicyInfo, response_serializer=_serialize),
        "ListPolicies": grpc.unary_unary_rpc_method_handler(servicer.ListPolicies, response_serializer=_serialize),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
