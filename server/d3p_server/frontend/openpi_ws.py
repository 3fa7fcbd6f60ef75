"""An openpi-compatible websocket endpoint (``--openpi-port``) over ``PolicyService``.

openpi's policy servers speak msgpack over a websocket: on connect the server sends its metadata;
then each binary message is an observation dict and each answer ``{"actions": array, ...}``; numpy
arrays travel as ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape": list}``. So
``openpi_client.WebsocketClientPolicy`` and its ``ActionChunkBroker`` drive a D3P policy unchanged.

One connection serves one control loop: its messages are answered in order, each as one request
to the batched engine (so many connections are batched together, unlike openpi's own server).

Observation dicts map onto a policy's keys: a key is the policy's own (``object``) or carries
openpi's ``observation/`` prefix (``observation/object``); ``observation/state`` (or ``state``) may
instead give the whole flat observation, the keys concatenated in the policy's order. ``prompt``
is accepted and ignored (these policies take no language). ``options`` may hold the D3P options of
``d3p.v1`` (policy, mode, steps, max_nfe, min_nfe, seed, request_id, timeout_ms, falcon_epsilon,
falcon_kappa; mode falcon continues the connection's earlier chains). The answer holds
``actions`` (float32 [Tp, Da], the only array, so openpi's ``ActionChunkBroker`` can slice the
answer by step), ``act_steps``, ``nfe``, ``levels`` (a list), ``policy``, ``mode``,
``policy_timing`` (queue_ms, compute_ms, total_ms) and, as openpi's server does, ``server_timing``
(infer_ms, and prev_total_ms from the second message on).

A message that cannot be answered gets a text frame with the error (openpi's client raises it as
a RuntimeError) and the connection stays open for the next one. The bearer token, when set, is
checked on the handshake (``Authorization: Bearer …``, or openpi's ``Api-Key …``); ``/healthz``
answers on the same port for probes.
"""

from __future__ import annotations

import http
import logging
import math
import ssl
import time
from typing import Any

import msgpack
import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from d3p.v1.codec import MAX_DIM, MAX_RANK, clip

from ..wire.errors import InvalidArgument, ServerError, public_message
from ..wire.messages import EngineRequest
from .auth import matches_token
from .service import Answer, Options, PolicyService
from .streams import FalconHistory

log = logging.getLogger("d3p.openpi")
TRANSPORT = "openpi"  # the transport label of d3p_requests_total
ARRAY_DTYPES = {"<f4", "<f8", "<f2", "<i4", "<i8", "|u1", "|b1"}  # accepted in messages; observations must be floats
OPTION_KEYS = {"policy", "mode", "steps", "max_nfe", "min_nfe", "seed", "request_id", "timeout_ms", "falcon_epsilon", "falcon_kappa"}


def pack_array(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


class _BadArray(ValueError):
    pass


def unpack_array(obj: dict) -> Any:
    """openpi's array encoding back to numpy, checked: a known dtype, a sane shape, the right bytes."""
    if b"__ndarray__" in obj:
        dtype, shape, data = obj.get(b"dtype"), obj.get(b"shape"), obj.get(b"data")
        if not isinstance(dtype, str) or dtype not in ARRAY_DTYPES:
            raise _BadArray(f"array dtype {clip(str(dtype))!r} is not one of {sorted(ARRAY_DTYPES)}")
        if not isinstance(shape, list | tuple) or len(shape) > MAX_RANK or not all(isinstance(d, int) and 0 <= d <= MAX_DIM for d in shape):
            raise _BadArray(f"array shape {clip(str(shape))} is not a list of at most {MAX_RANK} non-negative sizes")
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * np.dtype(dtype).itemsize:
            raise _BadArray(f"array of dtype {dtype} and shape {list(shape)} does not match its {len(data or b'')} bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        dtype = obj.get(b"dtype")
        if not isinstance(dtype, str) or dtype not in ARRAY_DTYPES:
            raise _BadArray(f"scalar dtype {clip(str(dtype))!r} is not one of {sorted(ARRAY_DTYPES)}")
        return np.dtype(dtype).type(obj.get(b"data"))
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=pack_array)


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=unpack_array)


def _options(raw: Any) -> tuple[Options, float | None]:
    if raw is None:
        return Options(), None
    if not isinstance(raw, dict):
        raise InvalidArgument("options", "must be a map of D3P options")
    unknown = sorted(str(k) for k in raw if k not in OPTION_KEYS)
    if unknown:
        raise InvalidArgument(f"options[{clip(unknown[0])!r}]", f"unknown option; the options are {sorted(OPTION_KEYS)}")
    for key in ("policy", "mode", "request_id"):
        if not isinstance(raw.get(key, ""), str):
            raise InvalidArgument(f"options.{key}", "must be a string")
    for key in ("steps", "max_nfe", "min_nfe", "seed"):
        v = raw.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            raise InvalidArgument(f"options.{key}", f"must be a non-negative integer, got {clip(repr(v))}")
    for key in ("falcon_epsilon", "falcon_kappa"):
        v = raw.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0):
            raise InvalidArgument(f"options.{key}", f"must be a non-negative number, got {clip(repr(v))}")
    timeout_ms = raw.get("timeout_ms")
    if timeout_ms is not None and (isinstance(timeout_ms, bool) or not isinstance(timeout_ms, int | float) or not timeout_ms > 0):
        raise InvalidArgument("options.timeout_ms", f"must be a positive number of milliseconds, got {clip(repr(timeout_ms))}")
    opts = Options(
        policy=raw.get("policy", ""),
        mode=raw.get("mode", ""),
        steps=raw.get("steps") or 0,
        max_nfe=raw.get("max_nfe") or 0,
        min_nfe=raw.get("min_nfe") or 0,
        seed=raw.get("seed"),
        request_id=raw.get("request_id", ""),
        falcon_epsilon=float(raw.get("falcon_epsilon") or 0.0),
        falcon_kappa=float(raw.get("falcon_kappa") or 0.0),
    )
    return opts, (float(timeout_ms) / 1000 if timeout_ms is not None else None)


def observation(service: PolicyService, message: Any) -> tuple[dict[str, np.ndarray], Options, float | None]:
    """An openpi observation dict as the policy's observation, the options and a timeout."""
    if not isinstance(message, dict):
        raise InvalidArgument("observation", f"each message must be a map of observation arrays, got {type(message).__name__}")
    opts, timeout_s = _options(message.get("options"))
    f = service.facts(opts.policy)
    obs: dict[str, np.ndarray] = {}
    for key, value in message.items():
        if key in ("options", "prompt"):
            continue
        if not isinstance(key, str):
            raise InvalidArgument("observation", f"keys must be strings, got {clip(repr(key))}")
        name = key.removeprefix("observation/")
        if name == "state":
            flat = value if isinstance(value, np.ndarray) else np.asarray(value, dtype=np.float64)
            if flat.ndim != 1 or flat.shape[0] != f.obs_dim:
                raise InvalidArgument(f"observation[{key!r}]", f"the flat state must have shape [{f.obs_dim}], got {list(flat.shape)}")
            for k, s in f.obs_slices.items():
                obs[k] = flat[s].reshape(f.obs_shapes[k])
            continue
        if name not in f.obs_shapes:
            raise InvalidArgument(
                f"observation[{clip(key)!r}]",
                f"unknown key; policy {f.name!r} takes {list(f.obs_keys)} (optionally as observation/KEY), or observation/state",
            )
        if name in obs:
            raise InvalidArgument(f"observation[{clip(key)!r}]", "given twice")
        try:
            obs[name] = value if isinstance(value, np.ndarray) else np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise InvalidArgument(f"observation[{clip(key)!r}]", "must be an array or a (nested) list of numbers") from None
    return obs, opts, timeout_s


class OpenPIEndpoint:
    """The websocket server; ``start`` binds it, ``close`` stops accepting and ends the connections."""

    def __init__(
        self, service: PolicyService, metadata: dict[str, Any], token: str | None, max_request_bytes: int, default_timeout_s: float
    ):
        self.service = service
        self.metadata = metadata
        self.token = token
        self.max_request_bytes = max_request_bytes
        self.default_timeout_s = default_timeout_s
        self.metrics = service.metrics
        self.server: Server | None = None
        self.port = 0

    async def start(self, host: str, port: int, ssl_context: ssl.SSLContext | None = None, reuse_port: bool = False) -> None:
        self.server = await serve(
            self._handle,
            host,
            port,
            compression=None,
            max_size=self.max_request_bytes,
            process_request=self._process_request,
            ssl=ssl_context,
            reuse_port=reuse_port,
        )
        self.port = next(iter(self.server.sockets)).getsockname()[1]

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.token is not None:
            header = request.headers.get("Authorization", "")
            if header.startswith("Api-Key "):  # openpi's client sends its key this way
                header = "Bearer " + header.removeprefix("Api-Key ")
            if not matches_token(header, self.token):
                self.metrics.count(TRANSPORT, "", "", "unauthenticated")
                response = connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong bearer token\n")
                response.headers["WWW-Authenticate"] = "Bearer"
                return response
        return None

    async def _handle(self, ws: ServerConnection) -> None:
        await ws.send(packb(self.metadata))
        prev_total_ms: float | None = None
        history = FalconHistory()  # the connection is the stream: mode falcon continues its chains
        while True:
            try:
                data = await ws.recv()
            except ConnectionClosed:
                return
            start = time.monotonic()
            try:
                answer = await self._answer(data, history)
            except ServerError as e:
                await self._send_or_stop(ws, public_message(e))
                continue
            answer["server_timing"] = {"infer_ms": (time.monotonic() - start) * 1000}
            if prev_total_ms is not None:
                answer["server_timing"]["prev_total_ms"] = prev_total_ms
            if not await self._send_or_stop(ws, packb(answer)):
                return
            prev_total_ms = (time.monotonic() - start) * 1000

    @staticmethod
    async def _send_or_stop(ws: ServerConnection, message: bytes | str) -> bool:
        try:
            await ws.send(message)
            return True
        except ConnectionClosed:
            return False

    async def _answer(self, data: bytes | str, history: FalconHistory | None = None) -> dict[str, Any]:
        async def decode(answer: Answer) -> tuple[EngineRequest, float | None]:
            if isinstance(data, str):
                raise InvalidArgument("message", "must be a binary msgpack frame, got text")
            try:
                message = unpackb(data)
            except _BadArray as e:
                raise InvalidArgument("observation", str(e)) from None
            except (ValueError, msgpack.UnpackException, TypeError) as e:
                self.metrics.undecodable.labels(transport=TRANSPORT).inc()
                raise InvalidArgument("message", f"not a msgpack observation: {clip(str(e), 100)}") from None
            obs, answer.options, timeout_s = observation(self.service, message)
            return self.service.validate(obs, answer.options, history), timeout_s

        result = await self.service.call(TRANSPORT, decode, default_timeout_s=self.default_timeout_s, history=history)
        return {
            "actions": np.array(result.chunk, dtype=np.float32),
            "act_steps": result.act_steps,
            "nfe": result.nfe,
            "levels": list(result.levels),  # a list: openpi's ActionChunkBroker slices every array by step
            "policy": result.policy,
            "mode": result.mode,
            "request_id": result.request_id,
            "policy_timing": {"queue_ms": result.queue_ms, "compute_ms": result.compute_ms, "total_ms": result.total_ms},
        }

    async def close(self) -> None:
        if self.server is not None:
            self.server.close(close_connections=True)
            await self.server.wait_closed()


def metadata(service: PolicyService) -> dict[str, Any]:
    """What a client receives on connect: the default policy's spec and every loaded policy."""
    default = service.info()
    return {"server": "d3p", "default_policy": default["name"], "policy": default, "policies": [p["name"] for p in service.list()]}
