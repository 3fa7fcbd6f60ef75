"""The gRPC servicer: converts messages and calls ``PolicyService``; no model code here.

Methods are registered with raw-bytes request handlers (``add_to_server``) rather than the
generated ones, so an undecodable body is this servicer's INVALID_ARGUMENT with one rate-limited log
line, not gRPC's UNKNOWN with a traceback per call.
"""

from __future__ import annotations

import logging

import grpc
from google.protobuf.message import Message

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb

from ..wire.errors import OUTCOMES, InvalidArgument, NotFound, Overloaded, ServerError, outcome_of, public_message
from ..wire.logutil import RateLimitedLog
from ..wire.messages import EngineRequest
from .convert import info_to_pb, options_from_pb, parse, request_from_pb, response_to_pb
from .service import Answer, PolicyService
from .streams import FalconHistory

log = logging.getLogger("d3p.grpc")
SERVICE = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
MAX_MESSAGE = 1000  # characters of a status message: well under gRPC's 16 KB metadata limit


class PolicyServicer:
    """``d3p.v1.PolicyService`` over ``PolicyService``. Register it with ``add_to_server``."""

    def __init__(self, service: PolicyService):
        self.service = service
        self.metrics = service.metrics
        self.limited = RateLimitedLog(log)

    async def _act(self, data: bytes, context: grpc.aio.ServicerContext) -> pb.ActResponse:
        """One Act call: the answer, or the call ended with the error's status."""
        try:
            return await self._answer(data, context)
        except ServerError as error:
            await abort(context, error)
            raise AssertionError("unreachable") from None  # context.abort raises

    async def _answer(self, data: bytes, context: grpc.aio.ServicerContext, history: FalconHistory | None = None) -> pb.ActResponse:
        """One request's answer, through the service's envelope; raises its ServerError.
        ``history``: the stream's Falcon history (StreamAct only)."""

        async def decode(answer: Answer) -> tuple[EngineRequest, float | None]:
            request = parse(pb.ActRequest, data, "grpc", self.metrics, self.limited)
            answer.options = options_from_pb(request.options)
            return request_from_pb(self.service, request, answer.options, history), context.time_remaining()

        return response_to_pb(await self.service.call("grpc", decode, size=len(data), history=history))

    async def Act(self, request: bytes, context):  # noqa: N802 (gRPC method names)
        return await self._act(request, context)

    async def StreamAct(self, request_iterator, context):  # noqa: N802
        # Responses in request order: one in flight per stream, as a control loop runs. A message
        # that fails is answered with ActResponse.error, and the stream goes on. The stream's Falcon
        # history lives here, so it ends with the stream.
        history = FalconHistory()
        async for request in request_iterator:
            try:
                yield await self._answer(request, context, history)
            except ServerError as e:
                yield pb.ActResponse(request_id=_request_id(request), error=error_to_pb(e))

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
    """End the call with the error's gRPC code (from ``errors.OUTCOMES``) and a bounded message;
    an Overloaded one also says when to retry (``retry-after-ms`` trailing metadata)."""
    if isinstance(error, Overloaded):
        context.set_trailing_metadata((("retry-after-ms", str(int(error.retry_after_s * 1000))),))
    code = grpc.StatusCode[OUTCOMES[outcome_of(error)].grpc]
    await context.abort(code, codec.clip(public_message(error), MAX_MESSAGE))


def serialize(message: Message) -> bytes:
    return message.SerializeToString()


def add_to_server(servicer: PolicyServicer, server: grpc.aio.Server) -> None:
    """Register the four methods with raw-bytes requests (the servicer parses them itself)."""
    handlers = {
        "Act": grpc.unary_unary_rpc_method_handler(servicer.Act, response_serializer=serialize),
        "StreamAct": grpc.stream_stream_rpc_method_handler(servicer.StreamAct, response_serializer=serialize),
        "GetPolicyInfo": grpc.unary_unary_rpc_method_handler(servicer.GetPolicyInfo, response_serializer=serialize),
        "ListPolicies": grpc.unary_unary_rpc_method_handler(servicer.ListPolicies, response_serializer=serialize),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))


def error_to_pb(e: ServerError) -> pb.Error:
    retry_ms = int(e.retry_after_s * 1000) if isinstance(e, Overloaded) else 0
    return pb.Error(code=e.status, message=codec.clip(public_message(e), MAX_MESSAGE), field=e.field or "", retry_after_ms=retry_ms)


def _request_id(data: bytes) -> str:
    """The request id of a stream message, to echo with its error ("" if it does not parse)."""
    try:
        return pb.ActRequest.FromString(data).options.request_id
    except Exception:  # undecodable: nothing to echo
        return ""
