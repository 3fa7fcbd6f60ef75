"""The HTTP transport (FastAPI): JSON for convenience, the protobuf ``ActRequest`` for large bodies.

POST /v1/act              Content-Type application/json (ActRequestModel; also when no Content-Type
                          is given) or application/x-protobuf (d3p.v1.ActRequest); others get 415
GET  /v1/policies         every loaded policy
GET  /v1/policies/{name}  one policy
GET  /healthz             the process is up
GET  /readyz              warm and accepting (false while draining)
GET  /metrics             Prometheus text format

Every error is ``{"error": {"code", "message", "field"?}}`` with the status the OpenAPI schema
documents for it; every answer to /v1/act is counted in ``d3p_requests_total``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Awaitable, Callable
from typing import Any, Literal

import numpy as np
from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, Field, ValidationError
from pydantic.json_schema import models_json_schema

from d3p.v1 import policy_pb2 as pb
from d3p.v1.codec import clip

from ..wire.errors import OUTCOMES, InvalidArgument, NotFound, Overloaded, ServerError, UnsupportedMediaType, outcome_of, public_message
from ..wire.logutil import RateLimitedLog
from ..wire.messages import ChunkResult, EngineRequest
from .convert import options_from_pb, parse, request_from_pb, response_to_pb
from .service import Answer, Options, PolicyService

PROTOBUF = "application/x-protobuf"
JSON = "application/json"
log = logging.getLogger("d3p.http")


class ActOptionsModel(BaseModel):
    policy: str = Field("", description="policy name; empty = the server's default")
    mode: Literal["", "d3p", "fixed", "cp", "falcon"] = Field(
        "",
        description="'d3p' (adaptor), 'fixed' (K steps), 'cp' (K jumps of a consistency student) or '' (the policy's default); "
        "'falcon' needs a stream (gRPC StreamAct or the openpi websocket) and is refused here",
    )
    steps: int = Field(0, ge=0, description="K for mode 'fixed' or 'cp'; 0 = all levels ('fixed'), one jump ('cp')")
    max_nfe: int = Field(0, ge=0, description="upper bound on NFE; 0 = none")
    min_nfe: int = Field(0, ge=0, description="lower bound on NFE; 0 = none")
    seed: int | None = Field(None, ge=0, le=2**63 - 1, description="seed of the initial noise; null = random")
    request_id: str = Field("", max_length=128, description="echoed back")
    timeout_ms: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="drop the request after this long (default: the server's)"
    )


class ActRequestModel(BaseModel):
    observation: dict[str, Any] = Field(..., description="one (nested) list of numbers per observation key")
    options: ActOptionsModel = Field(default_factory=lambda: ActOptionsModel())


class TimingModel(BaseModel):
    queue_ms: float = Field(..., description="arrival to the first denoising step")
    compute_ms: float = Field(..., description="first denoising step to the last")
    total_ms: float = Field(..., description="arrival to the answer")


class ActResponseModel(BaseModel):
    actions: list[list[float]] = Field(..., description="(Tp, Da) chunk in environment units; execute the first act_steps rows")
    nfe: int = Field(..., ge=1, description="base-network evaluations spent on this chunk")
    levels: list[int] = Field(..., description="noise levels visited, from N down to 0")
    timing: TimingModel
    policy: str
    checkpoint_digest: str = Field(..., description="SHA-256 of the served weights")
    request_id: str
    act_steps: int = Field(..., description="Ta: rows of the chunk to execute")
    mode: Literal["d3p", "fixed", "cp", "falcon"]
    nfe_cap: int = Field(0, ge=0, description="the NFE cap the latency objective applied to this chain (0 = none)")


class ErrorBody(BaseModel):
    code: str = Field(..., description="the gRPC status name in lower case: invalid_argument, not_found, …")
    message: str
    field: str | None = Field(None, description="the offending request field, when there is one")


class ErrorModel(BaseModel):
    error: ErrorBody


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    reasons = {
        401: "missing or wrong bearer token (when the server has one)",
        404: "no policy of that name",
        415: "a body that is neither JSON nor protobuf",
        422: "a request that does not fit the policy (the field is named)",
        429: "too many requests in flight; retry after the Retry-After header",
        500: "the step failed, or the policy produced a non-finite chunk (never sent)",
        503: "draining: the server is shutting down",
        504: "the request's deadline passed",
    }
    return {c: {"description": reasons[c], "content": {JSON: {"schema": {"$ref": "#/components/schemas/ErrorModel"}}}} for c in codes}


def result_json(r: ChunkResult) -> dict[str, Any]:
    return {
        "actions": r.chunk.tolist(),
        "nfe": r.nfe,
        "levels": r.levels,
        "timing": {"queue_ms": r.queue_ms, "compute_ms": r.compute_ms, "total_ms": r.total_ms},
        "policy": r.policy,
        "checkpoint_digest": r.checkpoint_digest,
        "request_id": r.request_id,
        "act_steps": r.act_steps,
        "mode": r.mode,
        "nfe_cap": r.nfe_cap,
    }


def _error(status: int, code: str, message: str, field: str | None = None, headers: dict | None = None) -> JSONResponse:
    body: dict[str, Any] = {"error": {"code": code, "message": clip(message, 1000)}}
    if field:
        body["error"]["field"] = clip(field)
    return JSONResponse(body, status_code=status, headers=headers)


def _error_for(e: BaseException) -> JSONResponse:
    """The JSON error answer for an exception raised while handling /v1/act (``errors.OUTCOMES``)."""
    code = outcome_of(e)
    headers = {"Retry-After": str(max(1, round(e.retry_after_s)))} if isinstance(e, Overloaded) else None
    return _error(OUTCOMES[code].http, code, public_message(e), getattr(e, "field", None), headers)


def _json_observation(raw: dict[str, Any]) -> dict[str, np.ndarray]:
    obs = {}
    for k, v in raw.items():
        try:
            obs[k] = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):  # ragged, not numbers, or an integer beyond float64
            raise InvalidArgument(f"observation[{clip(k)!r}]", "must be a (nested) list of finite numbers within float64's range") from None
    return obs


def _timeout_header(value: str) -> float:
    try:
        ms = float(value)
    except ValueError:
        ms = math.nan
    if not math.isfinite(ms) or ms <= 0:
        raise InvalidArgument("X-D3P-Timeout-Ms", f"must be a positive number of milliseconds, got {clip(value)!r}")
    return ms


def create_app(
    service: PolicyService,
    frontend_metrics: Callable[[], bytes],
    default_timeout_s: float | None,
    ready,
    engine_metrics: Callable[[], Awaitable[str]] | None = None,
) -> FastAPI:
    """``ready()`` says whether /readyz answers 200 (warm, not draining). ``/metrics`` serves
    ``frontend_metrics()`` (the frontends' families) followed by ``engine_metrics()`` (the engine
    process's)."""
    app = FastAPI(title="D3P policy server", version="1", description=__doc__)
    counters = service.metrics
    limited = RateLimitedLog(log)

    @app.post(
        "/v1/act",
        summary="One action chunk",
        openapi_extra={
            "requestBody": {
                "content": {
                    JSON: {"schema": {"$ref": "#/components/schemas/ActRequestModel"}},
                    PROTOBUF: {"schema": {"type": "string", "format": "binary", "description": "serialized d3p.v1.ActRequest"}},
                },
                "required": True,
            },
        },
        responses={
            200: {
                "description": "the chunk, its NFE, levels and timing (protobuf d3p.v1.ActResponse with Accept: application/x-protobuf)",
                "content": {
                    JSON: {"schema": {"$ref": "#/components/schemas/ActResponseModel"}},
                    PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
                },
            },
            **_errors(401, 404, 415, 422, 429, 500, 503, 504),
        },
        response_class=Response,
    )
    async def act(request: Request) -> Response:
        declared = request.headers.get("content-length")  # refused before reading: an oversize body never reaches memory
        size = int(declared) if declared is not None and declared.isdigit() else None

        async def decode(answer: Answer) -> tuple[EngineRequest, float | None]:
            ctype = request.headers.get("content-type", JSON).split(";")[0].strip().lower()
            if ctype not in (JSON, PROTOBUF):
                raise UnsupportedMediaType(f"Content-Type must be {JSON} or {PROTOBUF}, got {clip(ctype, 100)!r}")
            body = await request.body()
            service.check_size(len(body))
            timeout_ms: float | None = None
            if ctype == PROTOBUF:
                msg = parse(pb.ActRequest, body, "http", counters, limited)
                opts = answer.options = options_from_pb(msg.options)
                req = request_from_pb(service, msg, opts)
            else:
                try:
                    model = ActRequestModel.model_validate_json(body)
                except ValidationError as e:
                    err = e.errors()[0]
                    field = ".".join(str(p) for p in err["loc"]) or "request"
                    raise InvalidArgument(clip(field), err["msg"]) from None
                o = model.options
                opts = answer.options = Options(o.policy, o.mode, o.steps, o.max_nfe, o.min_nfe, o.seed, o.request_id)
                req = service.validate(_json_observation(model.observation), opts)
                timeout_ms = o.timeout_ms
            header_timeout = request.headers.get("x-d3p-timeout-ms")
            if header_timeout is not None:
                timeout_ms = _timeout_header(header_timeout)
            return req, timeout_ms / 1000 if timeout_ms is not None else None

        try:
            result = await service.call("http", decode, size=size, default_timeout_s=default_timeout_s)
        except ServerError as e:  # a bug arrives as Internal: a clean, counted 500
            return _error_for(e)
        if PROTOBUF in request.headers.get("accept", ""):
            return Response(response_to_pb(result).SerializeToString(), media_type=PROTOBUF)
        return JSONResponse(result_json(result))

    @app.get("/v1/policies", summary="Every loaded policy", responses=_errors(401))
    async def policies() -> dict:
        return {"policies": service.list()}

    @app.get("/v1/policies/{name}", summary="One policy's observation spec and facts", responses=_errors(401, 404))
    async def policy(name: str) -> Response:
        try:
            return JSONResponse(service.info(name))
        except NotFound as e:
            return _error_for(e)

    @app.get("/healthz", summary="Liveness")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: warm and accepting requests", responses={503: {"description": "warming up or draining"}})
    async def readyz() -> Response:
        if ready():
            return JSONResponse({"status": "ready"})
        return JSONResponse({"status": "not ready"}, status_code=503)

    @app.get(
        "/metrics",
        summary="Prometheus metrics",
        response_class=Response,
        responses={
            200: {"description": "Prometheus text exposition format", "content": {"text/plain": {"schema": {"type": "string"}}}},
            **_errors(401),
        },
    )
    async def prometheus_metrics() -> Response:
        text = frontend_metrics()
        if engine_metrics is not None:
            text += (await engine_metrics()).encode()
        return Response(text, media_type=CONTENT_TYPE_LATEST)

    def openapi() -> dict[str, Any]:
        # The request and response models live in components (no nested $defs), so schema tools
        # resolve every reference.
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            _, defs = models_json_schema(
                [(ActRequestModel, "validation"), (ActResponseModel, "serialization"), (ErrorModel, "serialization")],
                ref_template="#/components/schemas/{model}",
            )
            schema.setdefault("components", {}).setdefault("schemas", {}).update(defs["$defs"])
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
