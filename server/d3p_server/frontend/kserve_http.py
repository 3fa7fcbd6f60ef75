"""The Open Inference Protocol's HTTP/REST endpoints (KServe v2) on the FastAPI app.

GET  /v2                                   server metadata
GET  /v2/health/live, /v2/health/ready     liveness, readiness (open without a token, like /healthz)
GET  /v2/models/{name}[/versions/1]        model metadata
GET  /v2/models/{name}[/versions/1]/ready  200 when the server is ready and the model loaded
POST /v2/models/{name}[/versions/1]/infer  one chunk

Infer bodies are JSON (``data`` as a flat or nested list) or use Triton's binary tensor extension,
which ``tritonclient`` sends by default: an ``Inference-Header-Content-Length`` header gives the
length of the JSON part and each input's ``binary_data_size`` parameter its bytes after it. Outputs
come back as binary the same way when the request asks (``binary_data_output`` or an output's
``binary_data`` parameter), else as JSON lists. Errors are ``{"error": message}``: 400 for a bad
request, and 401, 404, 429, 503, 504 and 500 as on ``/v1/act``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from enum import Enum
from typing import Any

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response

from d3p.v1.codec import clip

from ..wire.errors import OUTCOMES, InvalidArgument, NotFound, Overloaded, ServerError, outcome_of, public_message
from ..wire.messages import ChunkResult, EngineRequest
from . import kserve
from .service import Answer, PolicyService

log = logging.getLogger("d3p.kserve")
TRANSPORT = "kserve_http"
HEADER_LENGTH = "inference-header-content-length"
OPEN_PATHS = ("/v2/health/live", "/v2/health/ready")
_ERROR_SCHEMA = {"type": "object", "properties": {"error": {"type": "string"}}, "required": ["error"]}
_REASONS = {
    400: "a request that does not fit the model (the message names the input or parameter)",
    401: "missing or wrong bearer token (when the server has one)",
    404: "no model of that name or version",
    429: "too many requests in flight; retry after the Retry-After header",
    500: "the step failed, or the policy produced a non-finite chunk",
    503: "warming up or draining",
    504: "the request's deadline passed",
}
_TENSOR = {
    "type": "object",
    "properties": {
        "name": {"type": "string"},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "datatype": {"type": "string", "enum": ["FP32", "FP64"]},
        "parameters": {"type": "object"},
        "data": {"type": "array", "description": "the values, flat or nested, row-major"},
    },
    "required": ["name", "shape", "datatype"],
}
INFER_BODY = {
    "content": {
        "application/json": {
            "schema": {
                "type": "object",
                "properties": {
                    "id": {"type": "string"},
                    "parameters": {"type": "object", "description": "mode, steps, max_nfe, min_nfe, seed, timeout (µs)"},
                    "inputs": {"type": "array", "items": _TENSOR},
                    "outputs": {"type": "array", "items": {"type": "object", "properties": {"name": {"type": "string"}}}},
                },
                "required": ["inputs"],
            }
        },
        "application/octet-stream": {"schema": {"type": "string", "format": "binary", "description": "Triton's binary tensor extension"}},
    },
    "required": True,
}


# The versioned routes share their handler with the unversioned ones and read the version from the
# path, so the parameter is declared here rather than in a signature.
VERSION_PARAMETER = {
    "name": "version",
    "in": "path",
    "required": True,
    "schema": {"type": "string"},
    "description": "the only version is 1",
}
VERSIONED: dict[str, Any] = {"parameters": [VERSION_PARAMETER]}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for the error statuses a route answers, with the protocol's error body."""
    return {c: {"description": _REASONS[c], "content": {"application/json": {"schema": _ERROR_SCHEMA}}} for c in codes}


def error_response(e: BaseException) -> JSONResponse:
    code = outcome_of(e)
    status = 400 if code in ("invalid_argument", "unsupported_media_type") else OUTCOMES[code].http
    headers = {"Retry-After": str(max(1, round(e.retry_after_s)))} if isinstance(e, Overloaded) else None
    return JSONResponse({"error": clip(public_message(e), 1000)}, status_code=status, headers=headers)


def _json_part(body: bytes, header_length: str | None) -> tuple[dict[str, Any], bytes]:
    """The request's JSON object and the binary bytes after it (b"" without the extension)."""
    split = len(body)
    if header_length is not None:
        if not header_length.isdigit() or int(header_length) > len(body):
            raise InvalidArgument("Inference-Header-Content-Length", f"must be a byte count within the body's {len(body)} bytes")
        split = int(header_length)
    try:
        obj = json.loads(body[:split])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InvalidArgument("request", f"the inference request is not JSON: {clip(str(e), 100)}") from None
    if not isinstance(obj, dict):
        raise InvalidArgument("request", "the inference request must be a JSON object")
    return obj, body[split:]


def _inputs(obj: dict[str, Any], binary: bytes) -> list[kserve.InputTensor]:
    raw_inputs = obj.get("inputs")
    if not isinstance(raw_inputs, list):
        raise InvalidArgument("inputs", "must be a list of tensors")
    out, offset = [], 0
    for i, t in enumerate(raw_inputs):
        if not isinstance(t, dict) or not isinstance(t.get("name"), str):
            raise InvalidArgument(f"inputs[{i}]", "must be an object with a name")
        name, field = t["name"], f"inputs[{clip(t['name'])!r}]"
        shape, datatype = t.get("shape"), t.get("datatype")
        if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
            raise InvalidArgument(field, "shape must be a list of non-negative integers")
        if not isinstance(datatype, str):
            raise InvalidArgument(field, "datatype must be a string such as 'FP32'")
        size = (t.get("parameters") or {}).get("binary_data_size")
        if size is not None:
            if isinstance(size, bool) or not isinstance(size, int) or size < 0 or offset + size > len(binary):
                raise InvalidArgument(field, f"binary_data_size {clip(str(size))} does not fit the {len(binary) - offset} bytes left")
            out.append(kserve.InputTensor(name, datatype, shape, raw=binary[offset : offset + size]))
            offset += size
            continue
        try:
            values = np.asarray(t.get("data"), dtype=np.float64).ravel()
        except (TypeError, ValueError, OverflowError):
            raise InvalidArgument(field, "data must be a (nested) list of numbers") from None
        out.append(kserve.InputTensor(name, datatype, shape, values=values))
    if offset != len(binary):
        raise InvalidArgument("request", f"{len(binary) - offset} bytes of binary data after the inputs that no input claims")
    return out


def _wants_binary(obj: dict[str, Any], params: dict[str, Any]) -> tuple[list[str], bool]:
    """(requested output names, whether they go back as binary)."""
    outs = obj.get("outputs") or []
    if not isinstance(outs, list) or not all(isinstance(o, dict) and isinstance(o.get("name"), str) for o in outs):
        raise InvalidArgument("outputs", "must be a list of objects with a name")
    binary = params.pop("binary_data_output", False) is True
    binary = binary or any((o.get("parameters") or {}).get("binary_data") is True for o in outs)
    return [o["name"] for o in outs], binary


def add_routes(app: FastAPI, service: PolicyService, default_timeout_s: float | None, ready: Callable[[], bool], version: str) -> None:
    tags: list[str | Enum] = ["Open Inference Protocol (KServe v2)"]

    @app.get("/v2", summary="Server metadata", tags=tags)
    async def server_metadata() -> dict:
        return {"name": kserve.SERVER_NAME, "version": version, "extensions": ["binary_tensor_data"]}

    @app.get("/v2/health/live", summary="Liveness", tags=tags)
    async def live() -> dict:
        return {"live": True}

    @app.get("/v2/health/ready", summary="Readiness", tags=tags, responses={503: {"description": _REASONS[503]}})
    async def server_ready() -> Response:
        return JSONResponse({"ready": ready()}, status_code=200 if ready() else 503)

    def model_or_error(name: str, version: str) -> Any:
        try:
            return kserve.model(service, name, version)
        except NotFound as e:
            return error_response(e)

    @app.get("/v2/models/{name}", summary="Model metadata", tags=tags, responses=responses(401, 404))
    @app.get(
        "/v2/models/{name}/versions/{version}", summary="Model metadata", tags=tags, responses=responses(401, 404), openapi_extra=VERSIONED
    )
    async def model_metadata(name: str, request: Request) -> Response:
        f = model_or_error(name, request.path_params.get("version", ""))
        return f if isinstance(f, Response) else JSONResponse(kserve.metadata(f))

    @app.get("/v2/models/{name}/ready", summary="Model readiness", tags=tags, responses=responses(401, 404, 503))
    @app.get(
        "/v2/models/{name}/versions/{version}/ready",
        summary="Model readiness",
        tags=tags,
        responses=responses(401, 404, 503),
        openapi_extra=VERSIONED,
    )
    async def model_ready(name: str, request: Request) -> Response:
        f = model_or_error(name, request.path_params.get("version", ""))
        if isinstance(f, Response):
            return f
        return JSONResponse({"name": f.name, "ready": ready()}, status_code=200 if ready() else 503)

    infer_errors = responses(400, 401, 404, 429, 500, 503, 504)

    @app.post(
        "/v2/models/{name}/infer", summary="One action chunk", tags=tags, responses=infer_errors, openapi_extra={"requestBody": INFER_BODY}
    )
    @app.post(
        "/v2/models/{name}/versions/{version}/infer",
        summary="One action chunk",
        tags=tags,
        responses=infer_errors,
        openapi_extra={"requestBody": INFER_BODY, **VERSIONED},
    )
    async def infer(name: str, request: Request) -> Response:
        declared = request.headers.get("content-length")
        size = int(declared) if declared is not None and declared.isdigit() else None
        parsed: dict[str, Any] = {}

        async def decode(answer: Answer) -> tuple[EngineRequest, float | None]:
            body = await request.body()
            service.check_size(len(body))
            f = kserve.model(service, name, request.path_params.get("version", ""))
            obj, binary = _json_part(body, request.headers.get(HEADER_LENGTH))
            params = obj.get("parameters") or {}
            if not isinstance(params, dict):
                raise InvalidArgument("parameters", "must be an object")
            request_id = obj.get("id", "")
            if not isinstance(request_id, str):
                raise InvalidArgument("id", "must be a string")
            requested, as_binary = _wants_binary(obj, params)
            opts, timeout_s = kserve.options(params, request_id)
            opts.policy = f.name
            answer.options = opts
            req, batched = kserve.engine_request(service, f, _inputs(obj, binary), opts)
            kserve.check_outputs(requested)  # before the work, not after it
            parsed.update(name=f.name, request_id=request_id, batched=batched, requested=requested, as_binary=as_binary)
            return req, timeout_s

        try:
            result = await service.call(TRANSPORT, decode, size=size, policy=name, default_timeout_s=default_timeout_s)
        except ServerError as e:  # a bug arrives as Internal: a clean, counted 500
            return error_response(e)
        return _answer(result=result, **parsed)


def _answer(name: str, request_id: str, result: ChunkResult, batched: bool, requested: list[str], as_binary: bool) -> Response:
    body: dict[str, Any] = {"model_name": name, "model_version": kserve.MODEL_VERSION, "parameters": kserve.response_parameters(result)}
    if request_id:
        body["id"] = request_id
    tensors = kserve.outputs(result, batched, requested)
    if not as_binary:
        body["outputs"] = [{"name": o.name, "datatype": o.datatype, "shape": o.shape, "data": o.array.ravel().tolist()} for o in tensors]
        return JSONResponse(body)
    blobs = [o.array.tobytes() for o in tensors]
    body["outputs"] = [
        {"name": o.name, "datatype": o.datatype, "shape": o.shape, "parameters": {"binary_data_size": len(b)}}
        for o, b in zip(tensors, blobs, strict=True)
    ]
    header = json.dumps(body).encode()
    return Response(
        header + b"".join(blobs),
        media_type="application/octet-stream",
        headers={"Inference-Header-Content-Length": str(len(header))},
    )
