"""The engine: a thread that loops schedule → execute → update, and hands results to asyncio.

Transports (gRPC, HTTP) never run model code: they validate, call ``Engine.submit`` and await the
returned future on their event loop. The engine thread answers each row the step it finishes,
through ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
import uuid

import numpy as np

from .errors import Cancelled, DeadlineExceeded, Internal, ServerError
from .logutil import RateLimitedLog
from .messages import ChunkResult, EngineRequest
from .metrics import Metrics
from .runner import PolicyRunner
from .scheduler import QueueFull, Row, Scheduler, Status

log = logging.getLogger("d3p.engine")


class Engine:
    """Owns the scheduler, the runners and the stepping thread."""

    def __init__(self, runners: dict[str, PolicyRunner], max_batch_size: int = 64, max_inflight: int = 256, metrics: Metrics | None = None):
        if not runners:
            raise ValueError("an engine needs at least one policy")
        self.runners = runners
        self.scheduler = Scheduler(max_batch_size, max_inflight)
        self.metrics = metrics or Metrics()
        self._limited = RateLimitedLog(log)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        # (policy, engine key) -> (loop of the caller, its future, the id to answer with)
        self._futures: dict[tuple[str, str], tuple[asyncio.AbstractEventLoop, asyncio.Future, str]] = {}
        self._stop = False
        self._paused = False
        self._thread: threading.Thread | None = None

    # --- lifecycle --------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="d3p-engine", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def pause(self) -> None:
        """Hold stepping (admission goes on): for swapping a policy's weights, and for tests that
        need requests to stay in flight."""
        with self._wake:
            self._paused = True

    def resume(self) -> None:
        with self._wake:
            self._paused = False
            self._wake.notify_all()

    @property
    def inflight(self) -> int:
        with self._lock:
            return self.scheduler.inflight

    def rows(self) -> list[Row]:
        """A snapshot of the admitted rows (their levels, NFE, deadlines)."""
        with self._lock:
            return self.scheduler.rows()

    def full(self) -> bool:
        """Whether a request arriving now would be refused. Lock-free: a hint for shedding load
        before decoding a request; ``submit`` remains the check that counts."""
        return self._stop or self.scheduler.inflight >= self.scheduler.max_inflight

    # --- submission (any thread with a running event loop) ----------------------------------------
    def submit(self, req: EngineRequest) -> tuple[str, asyncio.Future]:
        """Admit a request. Returns (engine key, future); the future resolves to a ChunkResult or
        raises DeadlineExceeded / Internal. The key (unique, unlike client request ids) is what
        ``cancel`` takes.

        Raises QueueFull at once when the server is at its in-flight limit.
        """
        runner = self.runners[req.policy]
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()
        key = uuid.uuid4().hex
        now = time.monotonic()
        row = Row(
            key=key,
            policy=req.policy,
            mode=req.mode,
            steps=req.steps,
            top_level=runner.num_levels,
            min_nfe=req.min_nfe,
            max_nfe=req.max_nfe,
            deadline=None if req.timeout_s is None else now + req.timeout_s,
            arrival=now,
            obs=req.obs,
            seed=req.seed,
        )
        with self._wake:
            if self._stop:
                raise QueueFull("engine is stopping")
            self.scheduler.add(row)  # may raise QueueFull
            self._futures[(req.policy, key)] = (loop, fut, req.request_id or key)
            self.metrics.inflight.labels(policy=req.policy).inc()
            self._wake.notify()
        return key, fut

    def cancel(self, policy: str, key: str) -> None:
        with self._wake:
            self.scheduler.cancel(policy, key)
            self._wake.notify()

    # --- the stepping thread ----------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._stop and (self._paused or not self.scheduler.has_work()):
                    self._wake.wait(timeout=0.5)
                if self._stop and not self.scheduler.has_work():
                    return
                plan = self.scheduler.schedule()
            for row in plan.dropped:
                self.runners[row.policy].forget([row.key])
                self._finish(row)
            if not plan.rows:
                continue
            runner = self.runners[plan.policy] if plan.policy else None
            assert runner is not None
            t0 = time.perf_counter()
            outcome = runner.execute(plan)
            dt = time.perf_counter() - t0
            self.metrics.engine_step.labels(policy=plan.policy).observe(dt)
            self.metrics.batch_rows.labels(policy=plan.policy).observe(len(plan.rows))
            if outcome.error:
                log.error("step of %d rows of %s failed: %s", len(plan.rows), plan.policy, outcome.error)
            with self._lock:
                finished = self.scheduler.update(plan, outcome)
            for row in finished:
                self._finish(row, outcome.actions.get(row.key))

    def _finish(self, row: Row, actions: np.ndarray | None = None) -> None:
        """Answer a row: its chunk (``actions``, for a row that reached level 0) or its error."""
        with self._lock:
            entry = self._futures.pop((row.policy, row.key), None)
        self.metrics.inflight.labels(policy=row.policy).dec()
        if entry is None:
            return
        loop, fut, client_id = entry
        runner = self.runners[row.policy]
        if row.status is Status.DONE and actions is None:
            row.status, row.error = Status.FAILED, "the runner returned no chunk for a finished row"
        if actions is not None and not np.isfinite(actions).all():
            # A robot must never receive a non-finite action: fail the row, never answer OK.
            self.metrics.nonfinite.labels(policy=row.policy).inc()
            self._limited.warning(
                f"nonfinite:{row.policy}", f"policy {row.policy} produced a non-finite action chunk; answered as an error"
            )
            row.status, row.error = Status.FAILED, f"policy {row.policy} produced a non-finite action chunk (NaN or Inf); it was not sent"
        if row.status is Status.DONE:
            assert actions is not None
            end = row.finished_at or time.monotonic()
            first = row.first_step or end
            result = ChunkResult(
                request_id=client_id,
                policy=row.policy,
                mode=row.mode,
                actions=actions,
                nfe=row.nfe,
                levels=list(row.levels),
                act_steps=runner.act_steps,
                checkpoint_digest=runner.digest,
                queue_ms=(first - row.arrival) * 1e3,
                compute_ms=(end - first) * 1e3,
                total_ms=(end - row.arrival) * 1e3,
            )
            self.metrics.observe_done(row.policy, row.mode, result.nfe, result.queue_ms / 1e3, result.total_ms / 1e3)
            loop.call_soon_threadsafe(_resolve, fut, result, None)
        else:
            error: ServerError
            if row.status is Status.EXPIRED:
                error = DeadlineExceeded(f"request {client_id} passed its deadline after {row.nfe} denoising steps")
            elif row.status is Status.CANCELLED:
                error = Cancelled(f"request {client_id} was cancelled")
            else:
                error = Internal(f"request {client_id} failed: {row.error}")
            loop.call_soon_threadsafe(_resolve, fut, None, error)


def _resolve(fut: asyncio.Future, result: ChunkResult | None, error: Exception | None) -> None:
    if fut.done():  # the caller went away (cancelled its await)
        return
    if error is not None:
        fut.set_exception(error)
    else:
        fut.set_result(result)


__all__ = ["ChunkResult", "Engine", "EngineRequest", "QueueFull"]
