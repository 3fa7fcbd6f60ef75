"""The HTTP transport (FastAPI): JSON for convenience, the protobuf ``ActRequest`` for large bodies.

POST /v1/act              JSON ActRequestModel, or Content-Type application/x-protobuf (d3p.v1.ActRequest)
GET  /v1/policies         every loaded policy
GET  /v1/policies/{name}  one policy
GET  /healthz             the process is up
GET  /readyz              warm and accepting (false while draining)
GET  /metrics             Prometheus text format
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field, ValidationError

from d3p.v1 import policy_pb2 as pb

from .engine import ActResult, RequestFailed
from .grpc_service import observation_from_pb, options_from_pb, response_to_pb
from .service import DeadlineExceeded, InvalidArgument, NotFound, Options, Overloaded, PolicyService, Unavailable

PROTOBUF = "application/x-protobuf"


class ActOptionsModel(BaseModel):
    policy: str = Field("", description="policy name; empty = the server's default")
    mode: Literal["", "d3p", "fixed"] = Field("", description="'d3p' (adaptor), 'fixed' (K steps) or '' (the policy's default)")
    steps: int = Field(0, ge=0, description="K for mode 'fixed'; 0 = all levels")
    max_nfe: int = Field(0, ge=0, description="upper bound on NFE; 0 = none")
    min_nfe: int = Field(0, ge=0, description="lower bound on NFE; 0 = none")
    seed: int | None = Field(None, ge=0, description="seed of the initial noise; null = random")
    request_id: str = Field("", max_length=128, description="echoed back")
    timeout_ms: float | None = Field(None, gt=0, description="drop the request after this long (default: the server's)")


class ActRequestModel(BaseModel):
    observation: dict[str, Any] = Field(..., description="one (nested) list of numbers per observation key")
    options: ActOptionsModel = Field(default_factory=lambda: ActOptionsModel())


def result_json(r: ActResult) -> dict[str, Any]:
    return {
        "actions": r.actions.tolist(),
        "nfe": r.nfe,
        "levels": r.levels,
        "timing": {"queue_ms": r.queue_ms, "compute_ms": r.compute_ms, "total_ms": r.total_ms},
        "policy": r.policy,
        "checkpoint_digest": r.checkpoint_digest,
        "request_id": r.request_id,
        "act_steps": r.act_steps,
        "mode": r.mode,
    }


def _error(status: int, code: str, message: str, field: str | None = None, headers: dict | None = None) -> JSONResponse:
    body: dict[str, Any] = {"error": {"code": code, "message": message}}
    if field:
        body["error"]["field"] = field
    return JSONResponse(body, status_code=status, headers=headers)


def _overloaded(e: Overloaded) -> JSONResponse:
    return _error(429, "resource_exhausted", str(e), headers={"Retry-After": str(max(1, round(e.retry_after_s)))})


def create_app(service: PolicyService, metrics_registry, max_request_bytes: int, default_timeout_s: float | None, ready) -> FastAPI:
    """``ready()`` says whether /readyz answers 200 (warm, not draining)."""
    app = FastAPI(title="D3P policy server", version="1", description=__doc__)

    @app.post(
        "/v1/act",
        summary="One action chunk",
        openapi_extra={
            "requestBody": {
                "content": {
                    "application/json": {"schema": ActRequestModel.model_json_schema()},
                    PROTOBUF: {"schema": {"type": "string", "format": "binary", "description": "serialized d3p.v1.ActRequest"}},
                },
                "required": True,
            }
        },
    )
    async def act(request: Request) -> Response:
        try:
            service.shed()  # before the body is read or parsed
        except Overloaded as e:
            return _overloaded(e)
        except Unavailable as e:
            return _error(503, "unavailable", str(e))
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > max_request_bytes:
            # Refuse before reading: an oversize body never reaches memory.
            return _error(422, "invalid_argument", f"{declared} bytes exceeds the limit of {max_request_bytes}", "request")
        body = await request.body()
        if len(body) > max_request_bytes:
            return _error(422, "invalid_argument", f"{len(body)} bytes exceeds the limit of {max_request_bytes}", "request")
        ctype = request.headers.get("content-type", "application/json").split(";")[0].strip()
        header_timeout = request.headers.get("x-d3p-timeout-ms")
        try:
            if ctype == PROTOBUF:
                msg = pb.ActRequest()
                try:
                    msg.ParseFromString(body)
                except Exception:
                    raise InvalidArgument("request", "body is not a serialized d3p.v1.ActRequest") from None
                obs, opts, timeout_ms = observation_from_pb(msg.observation), options_from_pb(msg.options), None
            else:
                try:
                    model = ActRequestModel.model_validate_json(body)
                except ValidationError as e:
                    err = e.errors()[0]
                    field = ".".join(str(p) for p in err["loc"]) or "request"
                    raise InvalidArgument(field, err["msg"]) from None
                obs = {}
                for k, v in model.observation.items():
                    try:
                        obs[k] = np.asarray(v, dtype=np.float64)
                    except (TypeError, ValueError):
                        raise InvalidArgument(f"observation[{k!r}]", "must be a (nested) list of numbers") from None
                o = model.options
                opts = Options(o.policy, o.mode, o.steps, o.max_nfe, o.min_nfe, o.seed, o.request_id)
                timeout_ms = o.timeout_ms
            if header_timeout is not None:
                try:
                    timeout_ms = float(header_timeout)
                except ValueError:
                    raise InvalidArgument("X-D3P-Timeout-Ms", "must be a number of milliseconds") from None
            timeout_s = timeout_ms / 1000 if timeout_ms is not None else default_timeout_s
            result = await service.act(obs, opts, timeout_s=timeout_s)
        except InvalidArgument as e:
            return _error(422, "invalid_argument", str(e), e.field)
        except NotFound as e:
            return _error(404, "not_found", str(e))
        except Overloaded as e:
            return _overloaded(e)
        except DeadlineExceeded as e:
            return _error(504, "deadline_exceeded", str(e))
        except Unavailable as e:
            return _error(503, "unavailable", str(e))
        except RequestFailed as e:
            return _error(500, "internal", str(e))
        if PROTOBUF in request.headers.get("accept", ""):
            return Response(response_to_pb(result).SerializeToString(), media_type=PROTOBUF)
        return JSONResponse(result_json(result))

    @app.get("/v1/policies", summary="Every loaded policy")
    async def policies() -> dict:
        return {"policies": service.list()}

    @app.get("/v1/policies/{name}", summary="One policy's observation spec and facts")
    async def policy(name: str) -> Response:
        try:
            return JSONResponse(service.info(name))
        except NotFound as e:
            return _error(404, "not_found", str(e))

    @app.get("/healthz", summary="Liveness")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: warm and accepting requests")
    async def readyz() -> Response:
        if ready():
            return JSONResponse({"status": "ready"})
        return JSONResponse({"status": "not ready"}, status_code=503)

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics() -> Response:
        return Response(generate_latest(metrics_registry), media_type=CONTENT_TYPE_LATEST)

    return app
