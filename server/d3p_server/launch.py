"""The launcher: the one place that starts an engine and wires it to a frontend.

    settings ──▶ engine_config ──▶ spawn_engine (the engine process)  ──┐
                               └─▶ InProcessEngine (a thread here)   ──┼─▶ make_engine ──▶ start_server
                                                                        │   (an EngineClient)
    supervisor: spawn_engine once, one socket per frontend ─────────────┘

``make_engine`` hands out either engine layout behind ``wire.client.EngineClient``, as vLLM's
``make_client`` does: ``--engine process`` (the default; many clients) or ``--engine inprocess``
(one robot at the edge). ``start_server`` builds the frontend over it. Only this module and the
supervisor import both wings.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Coroutine
from typing import Any

import msgspec

from .frontend.metrics import FrontendMetrics
from .frontend.server import VERSION, Server, start_transports
from .frontend.service import PolicyService
from .settings import ServerSettings
from .wire.client import EngineClient
from .wire.facts import PolicyFacts
from .wire.ipc import socket_pair
from .wire.messages import EngineConfig, encode_config
from .wire.remote import ProcessEngine


def engine_config(settings: ServerSettings) -> EngineConfig:
    """What the engine needs of the server's settings."""
    return EngineConfig(
        policies={n: str(p) for n, p in settings.policy_map().items()},
        device=settings.device,
        threads=settings.threads,
        max_batch_size=settings.max_batch_size,
        max_inflight=settings.max_inflight,
        log_level=settings.log_level,
        slo_p99_ms=settings.slo_p99_ms,
        obs_bound=settings.obs_bound,
    )


def spawn_engine(config: EngineConfig, socks: list[socket.socket], capture_stderr: bool = False) -> subprocess.Popen:
    """Start the engine process on the engine's ends of the socket pairs (one per frontend). The
    caller closes its copies of those ends once this returns. ``capture_stderr``: the caller reads
    the engine's stderr (a load error is its last line) and copies it on (``ProcessEngine``)."""
    fds = [s.fileno() for s in socks]
    cfg = msgspec.structs.replace(config, fds=fds, parent=os.getpid())
    return subprocess.Popen(
        [sys.executable, "-m", "d3p_server.engine.process", encode_config(cfg)],
        stdin=subprocess.DEVNULL,
        stderr=subprocess.PIPE if capture_stderr else None,
        text=True,
        pass_fds=fds,
    )


def make_engine(
    settings: ServerSettings, on_death: Callable[[int], None] | None = None, engine_sock: socket.socket | None = None, index: int = 0
) -> EngineClient:
    """The engine client for one frontend: attached to the supervisor's engine process over
    ``engine_sock`` (frontend ``index`` of several), or an engine of its own in the layout
    ``settings.engine`` names."""
    if engine_sock is not None:
        return ProcessEngine(engine_sock, settings.max_inflight, None, on_death, key_prefix=f"{index}.")
    config = engine_config(settings)
    if settings.engine == "inprocess":
        from .engine.inprocess import InProcessEngine  # imports torch: only this layout loads it here

        return InProcessEngine(config, on_death)
    ours, theirs = socket_pair()
    try:
        proc = spawn_engine(config, [theirs], capture_stderr=True)
    finally:
        theirs.close()  # the engine's end now lives in the engine
    return ProcessEngine(ours, settings.max_inflight, proc, on_death)


async def start_server(settings: ServerSettings, engine_sock: socket.socket | None = None, index: int = 0) -> Server:
    """Start the engine (or attach to the supervisor's), wait until it has warmed every policy,
    then bind every transport and report ready. Ports of 0 pick free ones."""
    metrics = FrontendMetrics()
    holder: dict = {}

    def on_death(code: int) -> None:
        if "server" in holder:
            asyncio.ensure_future(holder["server"].engine_died(code))

    engine = make_engine(settings, on_death, engine_sock, index)
    await engine.start()
    try:
        policies = {
            n: PolicyFacts.from_manifest(n, m, settings.obs_bound, engine.descriptions.get(n, "")) for n, m in engine.manifests.items()
        }
        service = PolicyService(engine, settings.default_policy or next(iter(policies)), policies, metrics, settings.max_request_bytes)
        metrics.set_build(VERSION, {n: f.digest for n, f in policies.items()})
        return await start_transports(settings, engine, service, metrics, holder)
    except BaseException:
        await engine.aclose()  # a port that cannot be bound, or a bad default policy, must not leave the engine behind
        raise


def drain_on_signals(server: Server) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, lambda: asyncio.ensure_future(server.drain_and_stop()))


def run(main: Coroutine[Any, Any, int]) -> int:
    """Run on uvloop where it is installed: the frontend's cost per request is mostly event-loop and
    gRPC machinery, and uvloop's loop costs about a third less CPU per call (docs/serving.md)."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    return uvloop.run(main)
