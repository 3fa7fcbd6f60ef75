"""The frontend's engine: one interface, two layouts (as vLLM's ``make_client`` hands out an
in-process or a multiprocess client). ``launch.make_engine`` picks one:

- ``remote.ProcessEngine``: the engine core in a process of its own, over a socket pair (many
  clients, a fleet: the frontend's event loop and torch never share an interpreter lock).
- ``engine.inprocess.InProcessEngine``: the engine core on a thread of this process (one robot at
  the edge, batch 1: no process hop).

``EngineClientBase`` is what both share: keys, the in-flight limit and each request's future.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from collections.abc import Callable
from typing import Protocol

from .errors import Overloaded, ServerError, Unavailable
from .ipc import State
from .messages import ChunkResult, EngineRequest

log = logging.getLogger("d3p.engine")


class EngineClient(Protocol):
    """What the frontend needs of an engine, in either layout."""

    alive: bool
    pid: int
    max_inflight: int
    manifests: dict[str, dict]  # policy name -> manifest, once started
    descriptions: dict[str, str]

    @property
    def inflight(self) -> int: ...

    def full(self) -> bool: ...

    def submit(self, req: EngineRequest) -> tuple[str, asyncio.Future[ChunkResult]]: ...

    def cancel(self, policy: str, key: str) -> None: ...

    async def start(self, timeout_s: float = 300.0) -> None: ...

    async def aclose(self) -> None: ...

    def kill(self) -> None: ...

    async def metrics_text(self) -> str: ...

    async def inspect(self) -> State | None: ...

    def pause(self) -> None: ...

    def resume(self) -> None: ...


class EngineClientBase:
    """Keys, the in-flight limit and the futures: a request's future resolves with its
    ``ChunkResult``, or raises the error the answer names. Subclasses send (``_send_request``,
    ``_send_cancel``) and call ``_resolve`` on the event loop with the answers."""

    def __init__(self, max_inflight: int, key_prefix: str = "", on_death: Callable[[int], None] | None = None):
        self.max_inflight = max_inflight
        self.on_death = on_death  # called with an exit status when the engine dies under its requests
        self.key_prefix = key_prefix  # keeps this frontend's keys apart from other frontends'
        self.alive = False
        self.pid = 0
        self.manifests: dict[str, dict] = {}
        self.descriptions: dict[str, str] = {}
        self._futures: dict[str, tuple[str, asyncio.Future[ChunkResult]]] = {}  # key -> (policy, future)
        self._ids = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def inflight(self) -> int:
        return len(self._futures)

    def full(self) -> bool:
        return not self.alive or len(self._futures) >= self.max_inflight

    def submit(self, req: EngineRequest) -> tuple[str, asyncio.Future[ChunkResult]]:
        """Hand a request to the engine; raises Unavailable (not running) or Overloaded (at the limit)."""
        if not self.alive:
            raise Unavailable("the engine is not running")
        if len(self._futures) >= self.max_inflight:
            raise Overloaded(f"{len(self._futures)} requests in flight (limit {self.max_inflight})")
        assert self._loop is not None  # set by start(), before alive
        req.key = f"{self.key_prefix}{next(self._ids)}"
        req.arrival = time.monotonic()
        fut: asyncio.Future[ChunkResult] = self._loop.create_future()
        self._futures[req.key] = (req.policy, fut)
        self._send_request(req)
        return req.key, fut

    def cancel(self, policy: str, key: str) -> None:
        if self.alive and key in self._futures:
            self._send_cancel(policy, key)

    def _send_request(self, req: EngineRequest) -> None:
        raise NotImplementedError

    def _send_cancel(self, policy: str, key: str) -> None:
        raise NotImplementedError

    def _resolve(self, results: list[ChunkResult]) -> None:
        """Answer the futures of these results (on the event loop)."""
        for r in results:
            entry = self._futures.pop(r.key, None)
            if entry is None or entry[1].done():
                continue
            error = r.error()
            if error is None:
                entry[1].set_result(r)
            else:
                entry[1].set_exception(error)

    def _died(self, code: int, what: str, why: str) -> None:
        """The engine is gone: fail every request in flight (UNAVAILABLE), log it, tell ``on_death``."""
        self.alive = False
        n = self._fail_all(Unavailable(f"{why}; retry when the server is back"))
        log.error("%s: failing %d in-flight requests", what, n)
        if self.on_death is not None:
            self.on_death(code)

    def _fail_all(self, error: ServerError) -> int:
        """Fail every request in flight with ``error``; how many there were."""
        n = len(self._futures)
        for _, fut in self._futures.values():
            if not fut.done():
                fut.set_exception(error)
        self._futures.clear()
        return n
