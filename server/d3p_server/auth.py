"""Bearer-token checks for both transports. Health checks and /healthz, /readyz stay open for probes."""

from __future__ import annotations

import hmac

import grpc
from fastapi import Request
from fastapi.responses import JSONResponse

OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")
OPEN_HTTP_PATHS = ("/healthz", "/readyz")


def _matches(header: str | None, token: str) -> bool:
    if not header or not header.startswith("Bearer "):
        return False
    return hmac.compare_digest(header[len("Bearer ") :].encode(), token.encode())


class TokenInterceptor(grpc.aio.ServerInterceptor):
    """Refuses calls without ``authorization: Bearer <token>`` metadata (UNAUTHENTICATED)."""

    def __init__(self, token: str):
        self.token = token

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
        return self._deny_stream if method.endswith("/StreamAct") else self._deny_unary


def token_middleware(token: str):
    async def check(request: Request, call_next):
        if request.url.path in OPEN_HTTP_PATHS or _matches(request.headers.get("authorization"), token):
            return await call_next(request)
        return JSONResponse(
            {"error": {"code": "unauthenticated", "message": "missing or wrong bearer token"}},
            status_code=401,
            headers={"WWW-Authenticate": "Bearer"},
        )

    return check
