"""Bearer-token checks for both transports and both protocols. Health checks (gRPC health, KServe's
ServerLive/ServerReady, /healthz, /readyz, /v2/health/*) stay open for probes."""

from __future__ import annotations

import hmac
from collections.abc import Callable

import grpc
from fastapi import Request
from fastapi.responses import JSONResponse

OPEN_GRPC_PREFIXES = (
    "/grpc.health.v1.Health/",
    "/grpc.reflection.",
    "/inference.GRPCInferenceService/ServerLive",
    "/inference.GRPCInferenceService/ServerReady",
)
OPEN_HTTP_PATHS = ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready")
# The calls counted in d3p_requests_total, by the transport label they are counted under.
ACT_GRPC_METHODS = {
    "/d3p.v1.PolicyService/Act": "grpc",
    "/d3p.v1.PolicyService/StreamAct": "grpc",
    "/inference.GRPCInferenceService/ModelInfer": "kserve_grpc",
}


def act_http_transport(path: str) -> str | None:
    """The transport label of an HTTP request counted in d3p_requests_total (None: not counted)."""
    if path == "/v1/act":
        return "http"
    if path.startswith("/v2/models/") and path.endswith("/infer"):
        return "kserve_http"
    return None


def matches_token(header: str | None, token: str) -> bool:
    """Whether an Authorization header value is ``Bearer <token>`` (compared in constant time)."""
    if not header or not header.startswith("Bearer "):
        return False
    return hmac.compare_digest(header[len("Bearer ") :].encode(), token.encode())


class TokenInterceptor(grpc.aio.ServerInterceptor):
    """Refuses calls without ``authorization: Bearer <token>`` metadata (UNAUTHENTICATED)."""

    def __init__(self, token: str, on_denied_act: Callable[[str], None] | None = None):
        self.token = token
        self.on_denied_act = on_denied_act  # counts refused Act calls in the request metrics, by transport

        async def deny(request, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong bearer token")

        async def deny_stream(request_iterator, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong bearer token")
            yield  # pragma: no cover

        self._deny_unary = grpc.unary_unary_rpc_method_handler(deny)
        self._deny_stream = grpc.stream_stream_rpc_method_handler(deny_stream)

    async def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(OPEN_GRPC_PREFIXES):
            return await continuation(handler_call_details)
        md = dict(handler_call_details.invocation_metadata or ())
        if matches_token(md.get("authorization"), self.token):
            return await continuation(handler_call_details)
        if self.on_denied_act is not None and method in ACT_GRPC_METHODS:
            self.on_denied_act(ACT_GRPC_METHODS[method])
        return self._deny_stream if method.endswith("/StreamAct") else self._deny_unary


def token_middleware(token: str, on_denied_act: Callable[[str], None] | None = None):
    async def check(request: Request, call_next):
        if request.url.path in OPEN_HTTP_PATHS or matches_token(request.headers.get("authorization"), token):
            return await call_next(request)
        transport = act_http_transport(request.url.path)
        if on_denied_act is not None and transport is not None:
            on_denied_act(transport)
        message = "missing or wrong bearer token"
        # Each protocol's error body: KServe v2's is {"error": message}.
        error = message if request.url.path.startswith("/v2") else {"code": "unauthenticated", "message": message}
        return JSONResponse(
            {"error": error},
            status_code=401,
            headers={"WWW-Authenticate": "Bearer"},
        )

    return check
