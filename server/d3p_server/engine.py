"""The in-process engine: a thread that drives ``EngineCore`` (schedule → execute → update) and
hands each answer to the asyncio caller that submitted it.

Transports (gRPC, HTTP) never run model code: they validate, call ``Engine.submit`` and await the
returned future on their event loop. The engine thread answers each row the step it finishes,
through ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import threading
import time
import uuid

from .core import Answer, EngineCore
from .messages import ChunkResult, EngineRequest
from .metrics import Metrics
from .runner import PolicyRunner
from .scheduler import QueueFull, Row


class Engine:
    """Owns the engine core and the stepping thread."""

    def __init__(
        self,
        runners: dict[str, PolicyRunner],
        max_batch_size: int = 64,
        max_inflight: int = 256,
        metrics: Metrics | None = None,
        slo_p99_ms: float | None = None,
    ):
        self.core = EngineCore(runners, max_batch_size, max_inflight, metrics, slo_p99_ms)
        self.runners = self.core.runners
        self.scheduler = self.core.scheduler
        self.metrics = self.core.metrics
        self.max_inflight = max_inflight
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        # (policy, engine key) -> (loop of the caller, its future)
        self._futures: dict[tuple[str, str], tuple[asyncio.AbstractEventLoop, asyncio.Future]] = {}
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

    async def aclose(self) -> None:
        """Stop after finishing what is admitted (the server's drain calls this)."""
        await asyncio.to_thread(self.stop)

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
        return self._stop or self.scheduler.inflight >= self.max_inflight

    async def metrics_text(self) -> str:
        """The engine's metrics when they live elsewhere; here they share the server's registry."""
        return ""

    # --- submission (any thread with a running event loop) ----------------------------------------
    def submit(self, req: EngineRequest) -> tuple[str, asyncio.Future]:
        """Admit a request. Returns (engine key, future); the future resolves to a ChunkResult or
        raises DeadlineExceeded / Internal. The key (unique, unlike client request ids) is what
        ``cancel`` takes.

        Raises QueueFull at once when the server is at its in-flight limit.
        """
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()
        key = uuid.uuid4().hex
        row = self.core.row_for(key, req, time.monotonic())
        with self._wake:
            if self._stop:
                raise QueueFull("engine is stopping")
            self.core.add(row)  # may raise QueueFull
            self._futures[(req.policy, key)] = (loop, fut)
            self._wake.notify()
        return key, fut

    def cancel(self, policy: str, key: str) -> None:
        with self._wake:
            self.core.cancel(policy, key)
            self._wake.notify()

    # --- the stepping thread ----------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._stop and (self._paused or not self.core.has_work()):
                    self._wake.wait(timeout=0.5)
                if self._stop and not self.core.has_work():
                    return
                plan = self.core.schedule()
            outcome = self.core.execute(plan)  # the lock is free: requests join meanwhile
            with self._lock:
                answers = self.core.update(plan, outcome)
            for a in answers:
                self._deliver(a)

    def _deliver(self, a: Answer) -> None:
        with self._lock:
            entry = self._futures.pop((a.row.policy, a.row.key), None)
        if entry is not None:
            loop, fut = entry
            loop.call_soon_threadsafe(_resolve, fut, a.result, a.error)


def _resolve(fut: asyncio.Future, result: ChunkResult | None, error: Exception | None) -> None:
    if fut.done():  # the caller went away (cancelled its await)
        return
    if error is not None:
        fut.set_exception(error)
    else:
        fut.set_result(result)


__all__ = ["ChunkResult", "Engine", "EngineRequest", "QueueFull"]
