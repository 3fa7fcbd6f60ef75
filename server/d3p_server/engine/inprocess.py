"""``InProcessEngine``: the engine core on a thread of the frontend's process (``--engine
inprocess``), behind the same ``wire.client.EngineClient`` interface as the engine process.

For one robot at the edge (batch 1), where a second process only adds two hops. The event loop
never runs model code: it appends requests to an inbox and wakes the engine thread, which runs the
same loop as the engine process (drain new rows, schedule, execute, update) and hands each step's
answers back with ``call_soon_threadsafe``. Everything the thread owns (the core, its scheduler,
its metrics buffers) is touched only by it; ``inspect`` and ``metrics_text`` run on it too.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from collections.abc import Callable
from typing import Any

from ..wire.client import EngineClientBase
from ..wire.errors import Unavailable
from ..wire.ipc import State
from ..wire.messages import ChunkResult, EngineConfig, EngineRequest
from .core import EngineCore
from .process import IDLE_POLL_MS, load_core

log = logging.getLogger("d3p.engine")


class InProcessEngine(EngineClientBase):
    def __init__(self, config: EngineConfig, on_death: Callable[[int], None] | None = None):
        super().__init__(config.max_inflight, on_death=on_death)
        self.config = config
        self._core: EngineCore | None = None
        self._lock = threading.Lock()
        self._inbox: list[EngineRequest] = []
        self._cancels: list[tuple[str, str]] = []
        self._calls: list[tuple[Callable[[EngineCore], Any], asyncio.Future]] = []  # run on the engine thread
        self._wake = threading.Event()
        self._paused = False
        self._stopping = False
        self._thread: threading.Thread | None = None

    # --- lifecycle --------------------------------------------------------------------------------
    async def start(self, timeout_s: float = 300.0) -> None:
        """Load and warm every policy (off the event loop), then start the engine thread."""
        self._loop = asyncio.get_running_loop()
        self._core = await asyncio.wait_for(asyncio.to_thread(load_core, self.config), timeout=timeout_s)
        self.manifests, self.descriptions = self._core.describe()
        self.pid = os.getpid()
        self._thread = threading.Thread(target=self._run, name="d3p-engine", daemon=True)
        self.alive = True
        self._thread.start()

    async def aclose(self) -> None:
        """Answer what the engine holds, then stop its thread."""
        self._stopping = True
        self._paused = False
        self._wake.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 30)
        self.alive = False

    def kill(self) -> None:
        self._stopping = True
        self._wake.set()

    # --- the engine surface -----------------------------------------------------------------------
    def _send_request(self, req: EngineRequest) -> None:
        with self._lock:
            self._inbox.append(req)
        self._wake.set()

    def _send_cancel(self, policy: str, key: str) -> None:
        with self._lock:
            self._cancels.append((policy, key))
        self._wake.set()

    async def metrics_text(self) -> str:
        def text(core: EngineCore) -> str:
            core.flush_metrics()
            return core.metrics.exposition().decode()

        return await self._on_engine(text) or ""

    async def inspect(self) -> State | None:
        def state(core: EngineCore) -> State:
            return State(0, core.scheduler.inflight, {n: r.held_rows for n, r in core.runners.items()}, self._paused)

        return await self._on_engine(state)

    def pause(self) -> None:
        """Hold stepping; admission goes on. Safe from any thread."""
        if not self.alive:
            raise Unavailable("the engine is not running")
        self._paused = True
        self._wake.set()

    def resume(self) -> None:
        self._paused = False
        self._wake.set()

    async def _on_engine(self, fn: Callable[[EngineCore], Any], timeout_s: float = 5.0) -> Any:
        """``fn(core)`` on the engine thread, between two steps (None if it does not answer)."""
        if not self.alive or self._loop is None:
            return None
        fut = self._loop.create_future()
        with self._lock:
            self._calls.append((fn, fut))
        self._wake.set()
        try:
            return await asyncio.wait_for(fut, timeout=timeout_s)
        except TimeoutError:
            return None

    # --- the engine thread ------------------------------------------------------------------------
    def _post(self, answers: list[ChunkResult]) -> None:
        assert self._loop is not None
        self._loop.call_soon_threadsafe(self._resolve, answers)

    def _run(self) -> None:
        try:
            self._loop_steps()
        except BaseException as e:  # a bug in the engine: fail what is in flight, as a dead engine process would
            log.exception("the engine thread failed")
            assert self._loop is not None
            self._loop.call_soon_threadsafe(self._died, 1, "engine thread failed", f"the engine failed ({type(e).__name__}: {e})")

    def _loop_steps(self) -> None:
        core = self._core
        assert core is not None and self._loop is not None
        while True:
            self._wake.clear()  # before draining: a submission after the drain sets it again
            with self._lock:
                rows, self._inbox = self._inbox, []
                cancels, self._cancels = self._cancels, []
                calls, self._calls = self._calls, []
            if rows:
                refused = core.admit(rows)
                if refused:
                    self._post(refused)
            for policy, key in cancels:
                core.cancel(policy, key)
            for fn, fut in calls:
                self._loop.call_soon_threadsafe(_settle, fut, fn(core))
            if not core.has_work() or self._paused:
                core.flush_metrics()  # idle: the histograms catch up off any request's path
                if self._stopping and not core.has_work():
                    return
                self._wake.wait(IDLE_POLL_MS / 1000)
                continue
            plan = core.schedule()
            answers = core.update(plan, core.execute(plan))
            if answers:
                self._post(answers)


def _settle(fut: asyncio.Future, value: Any) -> None:
    if not fut.done():
        fut.set_result(value)
