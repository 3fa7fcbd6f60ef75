"""``ProcessEngine``: the frontend's client of an engine process, over its end of a socket pair.

The launcher (``launch``) starts the engine process and hands this class the socket, and the
process when this frontend alone owns it. If the engine process dies, every in-flight request fails
at once with UNAVAILABLE, ``alive`` turns false and ``on_death`` is called (the server exits
non-zero; see docs/serving.md).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec

from .client import EngineClientBase
from .errors import Unavailable
from .ipc import SOCKET_BUFFER, Done, Inspect, MetricsRequest, MetricsText, Pause, Ready, Resume, State, Stop, Submit, encode, from_engine
from .messages import EngineRequest

log = logging.getLogger("d3p.ipc")


class ProcessEngine(EngineClientBase):
    """Sends rows to the engine process and resolves each request's future from its answers."""

    def __init__(
        self,
        sock: socket.socket,
        max_inflight: int,
        proc: subprocess.Popen | None = None,
        on_death: Callable[[int], None] | None = None,
        key_prefix: str = "",
    ):
        """``sock``: this frontend's end of the pair. ``proc``: the engine process when this frontend
        owns it (it then watches it, and its stderr is copied to ours); None when a supervisor
        started it for several frontends."""
        super().__init__(max_inflight, key_prefix, on_death)
        self._sock = sock
        self._sock.setblocking(False)
        self._proc = proc
        self._rows: list[EngineRequest] = []
        self._cancels: list[tuple[str, str]] = []
        self._flush_scheduled = False
        self._waiters: dict[int, asyncio.Future] = {}  # Inspect / MetricsRequest id -> its answer
        self._stopping = False
        self._outbox: collections.deque[bytes] = collections.deque()  # messages the socket had no room for yet
        self._ready: asyncio.Future | None = None

    # --- lifecycle --------------------------------------------------------------------------------
    async def start(self, timeout_s: float = 300.0) -> None:
        """Wait until the engine has loaded and warmed every policy."""
        try:
            await self._start(timeout_s)
        except BaseException:
            self.kill()
            self._close()
            raise

    async def _start(self, timeout_s: float) -> None:
        self._loop = asyncio.get_running_loop()
        self._ready = self._loop.create_future()
        # The event loop reads our end when it turns readable and drains it.
        self._loop.add_reader(self._sock.fileno(), self._drain)
        msg = await self._wait_ready(timeout_s)
        self.pid = msg.pid
        self.manifests = {k: json.loads(v) for k, v in msg.manifests.items()}
        self.descriptions = msg.descriptions
        self.alive = True
        self._drain()  # anything that arrived with Ready
        proc = self._proc
        if proc is None:
            return
        # Daemon threads: neither may hold the process open at exit.
        loop = self._loop
        threading.Thread(target=lambda: loop.call_soon_threadsafe(self._exited, proc.wait()), name="d3p-engine-watch", daemon=True).start()
        if proc.stderr is not None:  # the engine's log lines go to our stderr, unchanged
            threading.Thread(target=_copy_lines, args=(proc.stderr,), name="d3p-engine-log", daemon=True).start()

    async def _wait_ready(self, timeout_s: float) -> Ready:
        assert self._ready is not None
        deadline = time.monotonic() + timeout_s
        while True:
            proc = self._proc
            if proc is not None and proc.poll() is not None:
                err = (proc.stderr.read() if proc.stderr else "").strip().splitlines()
                last = err[-1].removeprefix("d3p-server: ") if err else ""
                raise ValueError(last or f"engine process exited with {proc.returncode} before it was ready")
            done, _ = await asyncio.wait([self._ready], timeout=0.1)
            if done:
                return self._ready.result()
            if time.monotonic() > deadline:
                raise ValueError(f"engine process not ready after {timeout_s:g} s")

    async def aclose(self) -> None:
        """Tell the engine this frontend has stopped: it finishes and answers what it holds. The
        engine process exits once every frontend has stopped; when this frontend owns it, wait."""
        self._stopping = True
        if self.alive:
            self._flush()
            self._send(encode(Stop()))
            deadline = time.monotonic() + 30
            if self._proc is None:
                while self._futures and self.alive and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
            else:
                while self._proc.poll() is None and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
        self.kill()
        self._close()

    def _close(self) -> None:
        if self._sock.fileno() >= 0:
            if self._loop is not None:
                self._loop.remove_reader(self._sock.fileno())
                self._loop.remove_writer(self._sock.fileno())
            self._sock.close()

    def kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()

    # --- the engine surface -----------------------------------------------------------------------
    def _send_request(self, req: EngineRequest) -> None:
        self._rows.append(req)
        self._schedule_flush()

    def _send_cancel(self, policy: str, key: str) -> None:
        self._cancels.append((policy, key))
        self._schedule_flush()

    async def metrics_text(self) -> str:
        """The engine process's metrics in Prometheus text format ("" if it does not answer)."""
        answer = await self._ask(MetricsRequest, timeout_s=2.0)
        return answer.text if isinstance(answer, MetricsText) else ""

    async def inspect(self) -> State | None:
        """What the engine holds (rows, runner state, paused), or None if it does not answer."""
        answer = await self._ask(Inspect, timeout_s=5.0)
        return answer if isinstance(answer, State) else None

    def pause(self) -> None:
        """Hold the engine's stepping; admission goes on. Safe from any thread: returns once sent."""
        self._send_from_any_thread(Pause())

    def resume(self) -> None:
        self._send_from_any_thread(Resume())

    async def _ask(self, message: type[MetricsRequest] | type[Inspect], timeout_s: float) -> Any:
        if not self.alive:
            return None
        n = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._waiters[n] = fut
        self._send(encode(message(n)))
        try:
            return await asyncio.wait_for(fut, timeout=timeout_s)
        except TimeoutError:
            return None
        finally:
            self._waiters.pop(n, None)

    def _send_from_any_thread(self, message: Pause | Resume) -> None:
        # One thread sends on the socket: the event loop's. Another thread hands it over and waits.
        loop = self._loop
        if loop is None or not self.alive:
            raise Unavailable("the engine process is not running")
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._flush()  # rows already submitted go first
            self._send(encode(message))
            return

        async def send() -> None:
            self._send_from_any_thread(message)

        asyncio.run_coroutine_threadsafe(send(), loop).result(timeout=10)

    # --- internals --------------------------------------------------------------------------------
    def _schedule_flush(self) -> None:
        # Everything submitted in this loop iteration goes out as one message.
        if not self._flush_scheduled:
            self._flush_scheduled = True
            asyncio.get_running_loop().call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_scheduled = False
        if not (self._rows or self._cancels) or not self.alive:
            return
        msg = encode(Submit(self._rows, self._cancels))
        self._rows, self._cancels = [], []
        self._send(msg)

    def _send(self, msg: bytes) -> None:
        """Send without blocking the event loop: a message the socket has no room for waits in the
        outbox, in order, until it turns writable (admission control bounds what can wait)."""
        if not self._outbox:
            try:
                self._sock.send(msg)
                return
            except BlockingIOError:
                pass
            except OSError:  # the engine's end is gone: its death is reported by _exited
                return
            if self._loop is not None:
                self._loop.add_writer(self._sock.fileno(), self._send_outbox)
        self._outbox.append(msg)

    def _send_outbox(self) -> None:
        while self._outbox:
            try:
                self._sock.send(self._outbox[0])
            except BlockingIOError:
                return
            except OSError:
                self._outbox.clear()
                break
            self._outbox.popleft()
        if self._loop is not None:
            self._loop.remove_writer(self._sock.fileno())

    def _drain(self) -> None:
        """Every message waiting from the engine, now (the event loop calls this when the socket
        turns readable)."""
        while self._sock.fileno() >= 0:
            try:
                frame = self._sock.recv(SOCKET_BUFFER)
            except BlockingIOError:
                return
            except OSError:
                frame = b""
            if not frame:  # the engine's end closed
                if self._loop is not None:
                    self._loop.remove_reader(self._sock.fileno())
                if self._proc is None:  # attached: no process to watch, so this is its death
                    if self._ready is not None and not self._ready.done():
                        self._ready.set_exception(ValueError("the engine process exited before it was ready"))
                    elif self.alive:  # after our Stop was answered, an engine that exits is no news
                        self._exited(0 if self._stopping and not self._futures else -1)
                return  # else its exit is reported by _exited
            try:
                msg = from_engine.decode(frame)
            except msgspec.DecodeError as e:
                log.error("refused a malformed frame from the engine process: %s", e)
                continue
            if isinstance(msg, Done):
                self._resolve(msg.rows)
            elif isinstance(msg, MetricsText | State):
                waiter = self._waiters.get(msg.id)
                if waiter is not None and not waiter.done():
                    waiter.set_result(msg)
            elif isinstance(msg, Ready) and self._ready is not None and not self._ready.done():
                self._ready.set_result(msg)

    def _exited(self, code: int) -> None:
        self.alive = False
        if not (self._stopping and code == 0):
            self._died(code, f"engine process {self.pid} exited with {code}", "the engine process exited")


def _copy_lines(stream) -> None:
    for line in stream:
        sys.stderr.write(line)
        sys.stderr.flush()
