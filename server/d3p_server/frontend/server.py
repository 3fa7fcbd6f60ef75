"""The frontend's server: every transport bound over one ``PolicyService``, readiness, and the drain.

``start_transports`` binds gRPC (d3p.v1, KServe v2's gRPC, health, reflection), HTTP (FastAPI:
/v1, KServe v2's REST, /metrics) and, with ``--openpi-port``, the openpi websocket, then reports
ready. ``Server.drain_and_stop``: readiness turns false, new requests get UNAVAILABLE / 503,
in-flight requests finish (up to ``--drain-timeout-s``), the engine is told to stop, the transports
close. The launcher (``launch.start_server``) builds the engine client and the service first.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.metadata
import logging
import socket
import ssl
from collections.abc import Iterator
from dataclasses import dataclass, field

import grpc
import uvicorn
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from d3p.v1 import policy_pb2

from ..settings import ServerSettings
from ..wire.client import EngineClient
from . import kserve_grpc, kserve_http, reflection
from .auth import TokenInterceptor, token_middleware
from .grpc_service import PolicyServicer, add_to_server
from .http_app import create_app
from .metrics import FrontendMetrics
from .openpi_ws import OpenPIEndpoint
from .openpi_ws import metadata as openpi_metadata
from .service import PolicyService

log = logging.getLogger("d3p.server")
try:
    VERSION = importlib.metadata.version("d3p-server")
except importlib.metadata.PackageNotFoundError:  # running from a source tree that was not installed
    VERSION = "0+unknown"
SERVICE_NAME = policy_pb2.DESCRIPTOR.services_by_name["PolicyService"].full_name


class _HttpServer(uvicorn.Server):
    """uvicorn without its own SIGINT/SIGTERM handling: the process drains both transports itself."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


@dataclass
class Server:
    """A running server: what tests and ``main`` hold on to."""

    settings: ServerSettings
    engine: EngineClient
    service: PolicyService
    grpc_server: grpc.aio.Server
    http_server: uvicorn.Server
    health: health.aio.HealthServicer
    grpc_port: int = 0
    http_port: int = 0
    openpi: OpenPIEndpoint | None = None  # with --openpi-port
    ready: bool = False
    exit_code: int = 0
    _http_task: asyncio.Task | None = None
    _draining: bool = False
    _stopped: asyncio.Event = field(default_factory=asyncio.Event)

    async def drain_and_stop(self) -> None:
        """Readiness false, refuse new work, let in-flight requests finish, stop both transports."""
        if self._draining:
            await self._stopped.wait()
            return
        self._draining = True
        log.info("draining: %d requests in flight", self.engine.inflight)
        self.ready = False
        self.service.accepting = False
        await self.health.set("", health_pb2.HealthCheckResponse.NOT_SERVING)
        await self.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.NOT_SERVING)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.settings.drain_timeout_s
        while self.engine.inflight and loop.time() < deadline:
            await asyncio.sleep(0.01)
        # Past the drain timeout the engine still finishes what it holds before it stops.
        await self.engine.aclose()
        await asyncio.sleep(0.05)  # let answered calls flush to their sockets
        if self.openpi is not None:
            await self.openpi.close()  # closes its connections (1001, going away)
        self.http_server.should_exit = True
        # Calls gRPC has taken in but whose handler has not run yet are refused (UNAVAILABLE) once
        # it runs; on a loaded machine that can take longer than a second, and a call still open
        # when the grace ends is CANCELLED. stop() returns as soon as the last one is answered.
        await self.grpc_server.stop(grace=5.0)
        if self._http_task is not None:
            await self._http_task
        self._stopped.set()
        log.info("stopped")

    async def engine_died(self, code: int) -> None:
        """The engine is gone (its requests already failed): stop serving, exit non-zero."""
        log.error("the engine exited with %d: stopping the server", code)
        self.exit_code = 1
        await self.drain_and_stop()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()


async def start_transports(
    settings: ServerSettings, engine: EngineClient, service: PolicyService, metrics: FrontendMetrics, holder: dict
) -> Server:
    """Bind every transport over ``service`` and report ready; ``holder["server"]`` is set to the
    result before any request can arrive."""

    def denied(transport: str) -> None:
        metrics.count(transport, "", "", "unauthenticated")

    def ready() -> bool:
        return holder["server"].ready

    interceptors = [TokenInterceptor(settings.token, denied)] if settings.token else []
    limit = settings.max_request_bytes * 4 + 1024  # our own check answers INVALID_ARGUMENT below this
    grpc_server = grpc.aio.server(
        interceptors=interceptors,
        options=[
            ("grpc.max_receive_message_length", limit),
            ("grpc.max_send_message_length", limit),
            ("grpc.so_reuseport", int(settings.frontends > 1)),
            # gRPC core cancels calls that wait for a handler beyond these counts (defaults 1000 and
            # 3000), answering CANCELLED before admission control can say RESOURCE_EXHAUSTED.
            ("grpc.server.max_pending_requests", 100_000),
            ("grpc.server.max_pending_requests_hard_limit", 100_000),
            # Clients' keepalive pings (PolicyClient's keepalive_s, ≥ 5 s), idle connections included;
            # gRPC's default refuses pings more often than every 5 minutes and drops the connection.
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", 5_000),
        ],
    )
    add_to_server(PolicyServicer(service), grpc_server)
    kserve_grpc.add_to_server(kserve_grpc.InferenceServicer(service, ready, VERSION), grpc_server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, grpc_server)
    reflection.enable(grpc_server, {SERVICE_NAME: policy_pb2.DESCRIPTOR, health.SERVICE_NAME: health_pb2.DESCRIPTOR}, kserve_grpc.SERVICE)
    address = f"{settings.host}:{settings.grpc_port}"
    if settings.tls_cert and settings.tls_key:
        creds = grpc.ssl_server_credentials([(settings.tls_key.read_bytes(), settings.tls_cert.read_bytes())])
        grpc_port = grpc_server.add_secure_port(address, creds)
    else:
        grpc_port = grpc_server.add_insecure_port(address)
    await grpc_server.start()

    app = create_app(
        service,
        metrics.exposition,
        settings.default_timeout_s,
        ready=ready,
        engine_metrics=engine.metrics_text,
    )
    kserve_http.add_routes(app, service, settings.default_timeout_s, ready, VERSION)
    if settings.token:
        app.middleware("http")(token_middleware(settings.token, denied))
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.http_port,
        log_level="warning",
        ssl_certfile=str(settings.tls_cert) if settings.tls_cert else None,
        ssl_keyfile=str(settings.tls_key) if settings.tls_key else None,
        lifespan="off",
        timeout_graceful_shutdown=5,
    )
    http_server = _HttpServer(config)
    server = Server(settings, engine, service, grpc_server, http_server, health_servicer, grpc_port=grpc_port)
    holder["server"] = server
    sockets = [_shared_listener(settings.host, settings.http_port)] if settings.frontends > 1 else None
    server._http_task = asyncio.create_task(http_server.serve(sockets=sockets))
    while not http_server.started:
        if server._http_task.done():
            await server._http_task  # raises the bind error
        await asyncio.sleep(0.01)
    server.http_port = http_server.servers[0].sockets[0].getsockname()[1]
    if settings.openpi_port is not None:
        server.openpi = OpenPIEndpoint(
            service, openpi_metadata(service), settings.token, settings.max_request_bytes, settings.default_timeout_s
        )
        await server.openpi.start(settings.host, settings.openpi_port, _ssl_context(settings), reuse_port=settings.frontends > 1)
    await health_servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    await health_servicer.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
    server.ready = True
    log.info(
        "ready: gRPC on %s:%d, HTTP on %s:%d%s, policies %s",
        settings.host,
        grpc_port,
        settings.host,
        server.http_port,
        f", openpi websocket on {settings.host}:{server.openpi.port}" if server.openpi else "",
        sorted(service.policies),
    )
    return server


def _ssl_context(settings: ServerSettings) -> ssl.SSLContext | None:
    if not (settings.tls_cert and settings.tls_key):
        return None
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.load_cert_chain(settings.tls_cert, settings.tls_key)
    return context


def _shared_listener(host: str, port: int) -> socket.socket:
    """A listening TCP socket with SO_REUSEPORT, so every frontend process accepts on the same port
    and the kernel spreads connections over them."""
    family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
    return socket.create_server((host, port), family=family, backlog=2048, reuse_port=True)
