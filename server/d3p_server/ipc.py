"""The frontend ↔ engine-process wire: msgspec/msgpack messages over a Unix SOCK_SEQPACKET pair.

No pickle: every message is one of the Structs below, decoded against its type (a malformed frame
is refused, never executed). Observations and chunks travel as raw little-endian float32 bytes.

    frontend  ──Submit / Stop / MetricsRequest / Pause / Resume / Inspect──▶  engine process
              ◀──Ready / Done / MetricsText / State─────────────────────────

The frontend makes the socket pair and starts the engine process with one end (``pass_fds``); with
``--frontends N`` the supervisor makes one pair per frontend and starts them all (``supervisor``).
The kernel keeps each message whole and in order. Submissions made in one event-loop iteration go out
as one ``Submit``; every engine step's answers come back as one ``Done``, so the IPC cost is per
step and per loop iteration, not per row.

``EngineClient`` is the frontend's engine: ``submit``/``cancel``/``full``/``inflight``, which is
all ``PolicyService`` needs of one.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np

from .errors import BY_STATUS, Internal, InvalidArgument, ServerError, Unavailable
from .messages import ChunkResult, EngineRequest
from .metrics import FrontendMetrics
from .scheduler import QueueFull

log = logging.getLogger("d3p.ipc")
SOCKET_BUFFER = 4 << 20  # bytes each way; also the largest message (a Done of 64 rows is ~40 KB)


# --- messages ----------------------------------------------------------------------------------
class FalconIn(msgspec.Struct, array_like=True):
    """``messages.FalconPrior`` on the wire."""

    epsilon: float
    kappa: float
    reference: bytes
    candidates: bytes
    levels: list[int]


class RowIn(msgspec.Struct, array_like=True):
    key: str
    policy: str
    mode: str
    steps: int
    min_nfe: int
    max_nfe: int
    seed: int | None
    timeout_s: float | None
    arrival: float  # time.monotonic() at the frontend: one clock for every process on the host
    request_id: str
    obs: bytes  # (obs_dim,) float32 little-endian
    falcon: FalconIn | None = None


class Submit(msgspec.Struct, tag="submit", array_like=True):
    rows: list[RowIn]
    cancels: list[tuple[str, str]]  # (policy, key)


class Stop(msgspec.Struct, tag="stop", array_like=True):
    """Finish every admitted row, answer it, then exit."""


class MetricsRequest(msgspec.Struct, tag="metrics", array_like=True):
    id: int


class Pause(msgspec.Struct, tag="pause", array_like=True):
    """Hold stepping; admission goes on (for swapping weights, and for tests that hold requests)."""


class Resume(msgspec.Struct, tag="resume", array_like=True):
    pass


class Inspect(msgspec.Struct, tag="inspect", array_like=True):
    id: int


class RowOut(msgspec.Struct, array_like=True):
    """One answered row. An error carries only the first six fields."""

    key: str
    status: str  # errors.OUTCOMES key
    message: str
    policy: str
    mode: str
    request_id: str
    actions: bytes = b""  # (Tp, Da) float32, empty unless status == "ok"
    shape: tuple[int, int] = (0, 0)
    nfe: int = 0
    levels: list[int] = msgspec.field(default_factory=list)
    act_steps: int = 0
    checkpoint_digest: str = ""
    queue_ms: float = 0.0
    compute_ms: float = 0.0
    total_ms: float = 0.0
    nfe_cap: int = 0
    trail_levels: list[int] = msgspec.field(default_factory=list)  # mode falcon: ChunkResult.trail
    trail: bytes = b""


class Done(msgspec.Struct, tag="done", array_like=True):
    rows: list[RowOut]


class Ready(msgspec.Struct, tag="ready", array_like=True):
    pid: int
    manifests: dict[str, str]  # policy name -> manifest JSON, for the frontend's PolicyFacts
    descriptions: dict[str, str]


class MetricsText(msgspec.Struct, tag="metrics_text", array_like=True):
    id: int
    text: str


class State(msgspec.Struct, tag="state", array_like=True):
    """The engine's answer to ``Inspect``: what it holds."""

    id: int
    rows: int  # admitted, not yet answered
    row_states: dict[str, int]  # policy -> rows whose tensors the runner keeps
    paused: bool


ToEngine = Submit | Stop | MetricsRequest | Pause | Resume | Inspect
FromEngine = Ready | Done | MetricsText | State

_encoder = msgspec.msgpack.Encoder()
encode = _encoder.encode
to_engine = msgspec.msgpack.Decoder(ToEngine)
from_engine = msgspec.msgpack.Decoder(FromEngine)


def result_of(out: RowOut) -> ChunkResult | ServerError:
    """A ``Done`` row as the frontend's answer: a chunk, or the error the engine named."""
    if out.status != "ok":
        cls = BY_STATUS.get(out.status, Internal)
        if cls is InvalidArgument:  # "field: reason", as InvalidArgument formats it
            field, _, reason = out.message.partition(": ")
            return InvalidArgument(field, reason)
        return cls(out.message)
    actions = np.frombuffer(out.actions, dtype="<f4").reshape(out.shape)
    return ChunkResult(
        request_id=out.request_id,
        policy=out.policy,
        mode=out.mode,
        actions=actions,
        nfe=out.nfe,
        levels=out.levels,
        act_steps=out.act_steps,
        checkpoint_digest=out.checkpoint_digest,
        queue_ms=out.queue_ms,
        compute_ms=out.compute_ms,
        total_ms=out.total_ms,
        nfe_cap=out.nfe_cap,
        trail_levels=out.trail_levels,
        trail=out.trail,
    )


# --- the frontend's engine ---------------------------------------------------------------------
class EngineClient:
    """Starts the engine process, sends it rows and resolves each request's future from its answers.

    If the engine process dies, every in-flight request fails at once with UNAVAILABLE, ``alive``
    turns false and ``on_death`` is called (the server exits non-zero; see docs/serving.md).
    """

    def __init__(
        self,
        config: dict[str, Any],
        max_inflight: int,
        metrics: FrontendMetrics,
        on_death: Callable[[int], None] | None = None,
        sock: socket.socket | None = None,
        key_prefix: str = "",
    ):
        """With ``sock``, attach to an engine process someone else started (the ``--frontends N``
        supervisor) over this end of its socket pair; ``key_prefix`` keeps this frontend's row keys
        apart from the other frontends'. Without, ``start`` starts the engine from ``config``."""
        self.config = config  # what the engine process needs: policies, device, threads, batch size
        self.key_prefix = key_prefix
        self.max_inflight = max_inflight
        self.metrics = metrics
        self.on_death = on_death
        self.alive = False
        self.pid = 0
        self.manifests: dict[str, dict] = {}
        self.descriptions: dict[str, str] = {}
        self._futures: dict[str, tuple[str, asyncio.Future]] = {}  # key -> (policy, future)
        self._rows: list[RowIn] = []
        self._cancels: list[tuple[str, str]] = []
        self._flush_scheduled = False
        self._waiters: dict[int, asyncio.Future] = {}  # Inspect / MetricsRequest id -> its answer
        self._ids = itertools.count(1)  # engine keys and request ids: unique per frontend
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        # One Unix SOCK_SEQPACKET pair: the kernel keeps each message whole and in order, and a
        # message wakes the blocked reader directly (docs/serving.md has the measurement that chose
        # it over ZeroMQ). The event loop reads our end when it turns readable and drains it.
        if sock is None:
            self._sock, child = socket_pair()
            self._child_sock: socket.socket | None = child
        else:
            self._sock, self._child_sock = sock, None
        self._sock.setblocking(False)
        self._outbox: collections.deque[bytes] = collections.deque()  # messages the socket had no room for yet
        self._ready: asyncio.Future | None = None
        self._proc: subprocess.Popen | None = None

    # --- lifecycle --------------------------------------------------------------------------------
    async def start(self, timeout_s: float = 300.0) -> None:
        """Start the engine process and wait until it has loaded and warmed every policy."""
        try:
            await self._start(timeout_s)
        except BaseException:
            self.kill()
            self._close()
            raise

    async def _start(self, timeout_s: float) -> None:
        self._loop = asyncio.get_running_loop()
        self._ready = self._loop.create_future()
        self._loop.add_reader(self._sock.fileno(), self._drain)
        if self._child_sock is None:  # attached: the supervisor watches the engine process
            try:
                msg = await asyncio.wait_for(self._ready, timeout=timeout_s)
            except TimeoutError:
                raise ValueError(f"engine process not ready after {timeout_s:g} s") from None
        else:
            msg = await self._spawn(timeout_s)
        self.pid = msg.pid
        self.manifests = {k: json.loads(v) for k, v in msg.manifests.items()}
        self.descriptions = msg.descriptions
        self.alive = True
        self._drain()  # anything that arrived with Ready
        proc = self._proc
        if proc is None:
            return
        # Daemon threads: neither may hold the process open at exit.
        loop = asyncio.get_running_loop()
        threading.Thread(target=lambda: loop.call_soon_threadsafe(self._exited, proc.wait()), name="d3p-engine-watch", daemon=True).start()
        if proc.stderr is not None:  # the engine's log lines go to our stderr, unchanged
            threading.Thread(target=_copy_lines, args=(proc.stderr,), name="d3p-engine-log", daemon=True).start()

    async def _spawn(self, timeout_s: float) -> Ready:
        deadline = time.monotonic() + timeout_s
        assert self._child_sock is not None and self._ready is not None
        cfg = {**self.config, "fds": [self._child_sock.fileno()], "parent": os.getpid()}
        self._proc = proc = subprocess.Popen(
            [sys.executable, "-m", "d3p_server.engine_proc", json.dumps(cfg)],
            stdin=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            pass_fds=(self._child_sock.fileno(),),
        )
        self._child_sock.close()  # the engine's end now lives in the engine
        while True:
            if proc.poll() is not None:
                err = (proc.stderr.read() if proc.stderr else "").strip().splitlines()
                last = err[-1].removeprefix("d3p-server: ") if err else ""
                raise ValueError(last or f"engine process exited with {proc.returncode} before it was ready")
            done, _ = await asyncio.wait([self._ready], timeout=0.1)
            if done:
                return self._ready.result()
            if time.monotonic() > deadline:
                proc.kill()
                raise ValueError(f"engine process not ready after {timeout_s:g} s")

    async def aclose(self) -> None:
        """Ask the engine to finish what it holds and exit; wait for it."""
        self._stopping = True
        if self._proc is None and self.alive:  # attached: stop our part, the engine goes on for the others
            self._flush()
            self._send(encode(Stop()))
            deadline = time.monotonic() + 30
            while self._futures and self.alive and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        elif self._proc is not None and self._proc.poll() is None:
            self._flush()
            self._send(encode(Stop()))
            deadline = time.monotonic() + 30
            while self._proc.poll() is None and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            if self._proc.poll() is None:
                self._proc.kill()
        self._close()

    def _close(self) -> None:
        if self._sock.fileno() >= 0:
            if self._loop is not None:
                self._loop.remove_reader(self._sock.fileno())
                self._loop.remove_writer(self._sock.fileno())
            self._sock.close()
        if self._child_sock is not None:
            self._child_sock.close()

    def kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()

    # --- the engine surface -----------------------------------------------------------------------
    @property
    def inflight(self) -> int:
        return len(self._futures)

    def full(self) -> bool:
        return not self.alive or len(self._futures) >= self.max_inflight

    def submit(self, req: EngineRequest) -> tuple[str, asyncio.Future]:
        if not self.alive:
            raise Unavailable("the engine process is not running")
        if len(self._futures) >= self.max_inflight:
            raise QueueFull(f"{len(self._futures)} requests in flight (limit {self.max_inflight})")
        assert self._loop is not None  # set by start(), before alive
        key = f"{self.key_prefix}{next(self._ids)}"
        fut = self._loop.create_future()
        self._futures[key] = (req.policy, fut)
        self._rows.append(
            RowIn(
                key,
                req.policy,
                req.mode,
                req.steps,
                req.min_nfe,
                req.max_nfe,
                req.seed,
                req.timeout_s,
                time.monotonic(),
                req.request_id,
                req.obs,
                None if req.falcon is None else FalconIn(**vars(req.falcon)),
            )
        )
        self._schedule_flush()
        return key, fut

    def cancel(self, policy: str, key: str) -> None:
        if self.alive and key in self._futures:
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
                for out in msg.rows:
                    entry = self._futures.pop(out.key, None)
                    if entry is None or entry[1].done():
                        continue
                    answer = result_of(out)
                    if isinstance(answer, ServerError):
                        entry[1].set_exception(answer)
                    else:
                        entry[1].set_result(answer)
            elif isinstance(msg, MetricsText | State):
                waiter = self._waiters.get(msg.id)
                if waiter is not None and not waiter.done():
                    waiter.set_result(msg)
            elif isinstance(msg, Ready) and self._ready is not None and not self._ready.done():
                self._ready.set_result(msg)

    def _exited(self, code: int) -> None:
        self.alive = False
        if self._stopping and code == 0:
            return
        log.error("engine process %d exited with %d: failing %d in-flight requests", self.pid, code, len(self._futures))
        for _, fut in self._futures.values():
            if not fut.done():
                fut.set_exception(Unavailable("the engine process exited; retry when the server is back"))
        self._futures.clear()
        if self.on_death is not None:
            self.on_death(code)


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """One frontend's link to the engine: a Unix SOCK_SEQPACKET pair with room for large steps."""
    pair = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in pair:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
    return pair


def _copy_lines(stream) -> None:
    for line in stream:
        sys.stderr.write(line)
        sys.stderr.flush()
