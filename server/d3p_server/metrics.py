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
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
    multiprocess,
)

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
NFE_BUCKETS = tuple(float(n) for n in range(1, 11)) + (15.0, 20.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"


class _Families:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        self._children: dict = {}

    def child(self, metric, *values: str):
        """``metric.labels(*values)``, looked up once: every label set here is bounded (policy
        names, modes, outcomes), and the hot path asks for the same few on every request."""
        key = (metric, values)
        c = self._children.get(key)
        if c is None:
            c = self._children[key] = metric.labels(*values)
        return c

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


class FrontendMetrics(_Families):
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


class EngineMetrics(_Families):
    def __init__(self, registry: CollectorRegistry | None = None):
        super().__init__(registry)
        r = self.registry
        ProcessCollector(namespace="d3p_engine", registry=r)
        self.latency = Histogram(
            "d3p_request_latency_seconds", "Arrival to answer, per request.", ["policy", "mode"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.queue = Histogram(
            "d3p_queue_time_seconds", "Arrival to the first denoising step.", ["policy", "mode"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.nfe = Histogram(
            "d3p_request_nfe", "Base-network evaluations per answered request.", ["policy", "mode"], buckets=NFE_BUCKETS, registry=r
        )
        self.batch_rows = Histogram("d3p_batch_rows", "Rows in each engine step.", ["policy"], buckets=BATCH_BUCKETS, registry=r)
        self.engine_step = Histogram(
            "d3p_engine_step_seconds",
            "Duration of one engine step (adaptor + forward + DDIM step).",
            ["policy"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.inflight = Gauge("d3p_inflight_requests", "Requests admitted and not yet answered.", ["policy"], registry=r)
        self.nonfinite = Counter(
            "d3p_nonfinite_chunks_total",
            "Action chunks with NaN or Inf that the server refused to send (answered INTERNAL / 500).",
            ["policy"],
            registry=r,
        )
        self.nfe_cap = Gauge(
            "d3p_nfe_cap", "NFE cap the latency objective applies to d3p rows now (0 = none; needs --slo-p99-ms).", registry=r
        )

    def observe_done(self, policy: str, mode: str, nfe: int, queue_s: float, total_s: float) -> None:
        self.child(self.latency, policy, mode).observe(total_s)
        self.child(self.queue, policy, mode).observe(queue_s)
        self.child(self.nfe, policy, mode).observe(nfe)
