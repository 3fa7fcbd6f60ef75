"""Prometheus metrics with stable names, labelled by policy and mode.

Each process owns the families it observes, so one ``/metrics`` answer is this frontend's families
followed by the engine's, and no family appears twice:

- ``FrontendMetrics`` (every frontend process): requests answered by transport and outcome, load
  shed before the engine, undecodable bodies. With ``--frontends N`` these are counted in
  prometheus_client's multiprocess mode (``PROMETHEUS_MULTIPROC_DIR``, set by the supervisor), so any
  frontend's ``/metrics`` reports the sum over all of them.
- ``EngineMetrics`` (the engine process): latency, queue time, NFE, batch rows, step time, in-flight
  rows, non-finite chunks and the latency objective's NFE cap; a frontend asks for them over IPC.

Both carry prometheus_client's process collector (CPU, memory, file descriptors), the frontend's
as ``process_*`` and the engine's as ``d3p_engine_process_*``, so one scrape shows both processes;
the frontend adds the platform collector (``python_info``) and ``d3p_build_info`` (the server's
version and, per loaded policy, its checkpoint digest).
"""

from __future__ import annotations

import os

from prometheus_client import (
    PLATFORM_COLLECTOR,
    CollectorRegistry,
    Counter,
    Gauge,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
    multiprocess,
)

from ..wire.metrics import Families

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"


class FrontendMetrics(Families):
    def __init__(self, registry: CollectorRegistry | None = None):
        super().__init__(registry)
        r = self.registry
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        self.build_info = Gauge(
            "d3p_build_info",
            "1 per loaded policy: the server's version and the policy's checkpoint digest.",
            ["version", "policy", "checkpoint_digest"],
            registry=r,
            multiprocess_mode="max",  # every frontend sets the same 1: one series, not one per process
        )
        # Counted once per Act request by the transport that answered it, errors included; the
        # labels are bounded: loaded policy names or "", "d3p"/"fixed"/"cp"/"", errors.OUTCOMES.
        self.requests = Counter(
            "d3p_requests_total", "Act requests answered, by transport and outcome.", ["transport", "policy", "mode", "status"], registry=r
        )
        self.rejected = Counter("d3p_rejected_total", "Requests refused before admission, by reason.", ["policy", "reason"], registry=r)
        self.undecodable = Counter(
            "d3p_undecodable_requests_total", "Request bodies that are not the message they claim to be.", ["transport"], registry=r
        )

    def count(self, transport: str, policy: str, mode: str, status: str) -> None:
        self.child(self.requests, transport, policy, mode, status).inc()

    def set_build(self, version: str, digests: dict[str, str]) -> None:
        """``d3p_build_info``: one series per loaded policy (``digests``: policy name → weights SHA-256)."""
        for policy, digest in digests.items():
            self.build_info.labels(version, policy, digest).set(1)

    def exposition(self) -> bytes:
        """This process's counts or, in multiprocess mode, the sum over every frontend process."""
        path = os.environ.get(MULTIPROC_ENV)
        if not path:
            return super().exposition()
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry, path=path)
        ProcessCollector(registry=registry)  # this frontend's process
        registry.register(PLATFORM_COLLECTOR)
        return generate_latest(registry)
