"""Protobuf messages <-> the server's request and answer types, shared by both transports (the HTTP
transport accepts and returns the same messages as gRPC)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError, Message

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb

from ..wire.errors import InvalidArgument
from ..wire.logutil import RateLimitedLog
from ..wire.messages import ChunkResult, EngineRequest
from .service import Options, PolicyService
from .streams import FalconHistory

_F32 = np.dtype("<f4")


def options_from_pb(o: pb.ActOptions) -> Options:
    if o.mode not in codec.MODE_NAMES:
        raise InvalidArgument("options.mode", f"unknown mode enum {o.mode}")
    return Options(
        policy=o.policy,
        mode=codec.MODE_NAMES[o.mode],
        steps=o.steps,
        max_nfe=o.max_nfe,
        min_nfe=o.min_nfe,
        seed=o.seed if o.HasField("seed") else None,
        request_id=o.request_id,
        # params.falcon, or the flat fields 8 and 9 of clients written before the oneof
        falcon_epsilon=o.falcon.epsilon if o.HasField("falcon") else o.falcon_epsilon,
        falcon_kappa=o.falcon.kappa if o.HasField("falcon") else o.falcon_kappa,
    )


def observation_from_pb(tensors, shapes: Mapping[str, Sequence[int]] | None = None) -> dict:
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


def request_from_pb(service: PolicyService, request: pb.ActRequest, opts: Options, history: FalconHistory | None = None) -> EngineRequest:
    """An ``ActRequest`` as the engine's request. Float32 tensors of exactly the spec's keys and
    shapes take the fast path (their bytes joined, values screened by the engine); anything else is
    decoded and checked in full here, which converts float64 and names what is wrong.
    ``opts``: ``options_from_pb(request.options)``, which the caller keeps for its metric labels."""
    f = service.facts(opts.policy)
    flat = f.float32_observation(request.observation)
    if flat is None:
        return service.validate(observation_from_pb(request.observation, f.obs_shapes), opts, history)
    return service.request(f, flat, opts, history)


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
        actions=pb.Tensor(name="actions", shape=r.shape, dtype=pb.DTYPE_FLOAT32, data=r.actions),
        nfe=r.nfe,
        levels=r.levels,
        timing=pb.Timing(queue_ms=r.queue_ms, compute_ms=r.compute_ms, total_ms=r.total_ms),
        policy=r.policy,
        checkpoint_digest=r.checkpoint_digest,
        request_id=r.request_id,
        act_steps=r.act_steps,
        mode=codec.MODES[r.mode],
        nfe_cap=r.nfe_cap,
    )


def info_to_pb(i: dict) -> pb.PolicyInfo:
    def spec(d: dict) -> pb.TensorSpec:
        return pb.TensorSpec(name=d["name"], shape=d["shape"], dtype=codec.DTYPES[d["dtype"]])

    return pb.PolicyInfo(
        name=i["name"],
        task=i["task"],
        observation=[spec(o) for o in i["observation"]],
        action=spec(i["action"]),
        act_steps=i["act_steps"],
        num_levels=i["num_levels"],
        has_adaptor=i["has_adaptor"],
        adaptor_trained=i["adaptor_trained"],
        default_mode=codec.MODES[i["default_mode"]],
        checkpoint_digest=i["checkpoint_digest"],
        description=i["description"],
        is_default=i["is_default"],
    )
