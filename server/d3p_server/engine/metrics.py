"""The engine's Prometheus metrics: latency, queue time, NFE, batch rows, step time, in-flight
rows, non-finite chunks and the latency objective's NFE cap, labelled by policy and mode. In the
process layout a frontend asks for them over IPC and serves them after its own; the engine's
process collector is ``d3p_engine_process_*``."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector

from ..wire.metrics import Families

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
NFE_BUCKETS = tuple(float(n) for n in range(1, 11)) + (15.0, 20.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)


class EngineMetrics(Families):
    def __init__(self, registry: CollectorRegistry | None = None):
        super().__init__(registry)
        r = self.registry
        # In the in-process layout this is the frontend's own process, under the engine's name.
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
