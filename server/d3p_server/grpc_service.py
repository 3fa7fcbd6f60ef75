"""The gRPC servicer: converts messages and calls ``PolicyService``; no model code here."""

from __future__ import annotations

import grpc

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb
from d3p.v1 import policy_pb2_grpc as pb_grpc

from .engine import ActResult, RequestFailed
from .service import DeadlineExceeded, InvalidArgument, NotFound, Options, Overloaded, PolicyService, Unavailable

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


def observation_from_pb(tensors) -> dict:
    obs = {}
    for t in tensors:
        if t.name in obs:
            raise InvalidArgument(f"observation[{t.name!r}]", "given twice")
        try:
            obs[t.name] = codec.decode(t)
        except codec.TensorDecodeError as e:
            raise InvalidArgument(e.field, str(e).split(": ", 1)[1]) from None
    return obs


def response_to_pb(r: ActResult) -> pb.ActResponse:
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


class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, service: PolicyService, max_request_bytes: int):
        self.service = service
        self.max_request_bytes = max_request_bytes

    async def _act(self, request: pb.ActRequest, context: grpc.aio.ServicerContext) -> pb.ActResponse:
        try:
            self.service.shed(request.options.policy)
            size = request.ByteSize()
            if size > self.max_request_bytes:
                raise InvalidArgument("request", f"{size} bytes exceeds the limit of {self.max_request_bytes}")
            obs = observation_from_pb(request.observation)
            remaining = context.time_remaining()
            result = await self.service.act(obs, options_from_pb(request.options), timeout_s=remaining)
            return response_to_pb(result)
        except InvalidArgument as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except NotFound as e:
            await context.abort(grpc.StatusCode.NOT_FOUND, str(e))
        except Overloaded as e:
            context.set_trailing_metadata((("retry-after-ms", str(int(e.retry_after_s * 1000))),))
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(e))
        except DeadlineExceeded as e:
            await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(e))
        except Unavailable as e:
            await context.abort(grpc.StatusCode.UNAVAILABLE, str(e))
        except RequestFailed as e:
            await context.abort(grpc.StatusCode.INTERNAL, str(e))
        raise AssertionError("unreachable")  # context.abort raises

    async def Act(self, request, context):  # noqa: N802 (gRPC method names)
        return await self._act(request, context)

    async def StreamAct(self, request_iterator, context):  # noqa: N802
        # Responses in request order: one in flight per stream, as a control loop runs.
        async for request in request_iterator:
            yield await self._act(request, context)

    async def GetPolicyInfo(self, request, context):  # noqa: N802
        try:
            return info_to_pb(self.service.info(request.policy))
        except NotFound as e:
            await context.abort(grpc.StatusCode.NOT_FOUND, str(e))

    async def ListPolicies(self, request, context):  # noqa: N802
        return pb.ListPoliciesResponse(policies=[info_to_pb(i) for i in self.service.list()])
