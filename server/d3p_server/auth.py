"""Bearer-token checks for both transports. Health checks and /healthz, /readyz stay open for probes."""

from __future__ import annotations

import hmac
from collections.abc import Callable

import grpc
from fastapi import Request
from fastapi.responses import JSONResponse

OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")
OPEN_HTTP_PATHS = ("/healthz", "/readyz")
ACT_GRPC_METHODS = ("/d3p.v1.PolicyService/Act", "/d3p.v1.PolicyService/StreamAct")
ACT_HTTP_PATH = "/v1/act"


def _matches(header: str | None, token: str) -> bool:
    if not header or not header.startswith("Bearer "):
        return False
    return hmac.compare_digest(header[len("Bearer ") :].encode(), token.encode())


class TokenInterceptor(grpc.aio.ServerInterceptor):
    """Refuses calls without ``authorization: Bearer <token>`` metadata (UNAUTHENTICATED)."""

    def __init__(self, token: str, on_denied_act: Callable[[], None] | None = None):
        self.token = token
        self.on_denied_act = on_denied_act  # counts refused Act calls in the request metrics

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
        if _matches(md.get("authorization"), self.token):
            return await continuation(handler_call_details)
        if self.on_denied_act is not None and method in ACT_GRPC_METHODS:
            self.on_denied_act()
        return self._deny_stream if method.endswith("/StreamAct") else self._deny_unary


def token_middleware(token: str, on_denied_act: Callable[[], None] | None = None):
    async def check(request: Request, call_next):
        if request.url.path in OPEN_HTTP_PATHS or _matches(request.headers.get("authorization"), token):
            return await call_next(request)
        if on_denied_act is not None and request.url.path == ACT_HTTP_PATH:
            on_denied_act()
        return JSONResponse(
            {"error": {"code": "unauthenticated", "message": "missing or wrong bearer token"}},
            status_code=401,
            headers={"WWW-Authenticate": "Bearer"},
        )

    return check
