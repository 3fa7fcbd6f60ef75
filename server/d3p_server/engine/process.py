"""The engine process: ``EngineCore`` fed over one socket pair per frontend process. Only
``launch.spawn_engine`` starts it, for the single server and the ``--frontends N`` supervisor
alike, passing the sockets' descriptors in the config (``wire.messages.EngineConfig``, as JSON).

    python -m d3p_server.engine.process CONFIG_JSON

The loop: drain every message waiting on the sockets, run one step, send that step's answers as one
``Done`` per frontend. While rows are in flight it polls without sleeping; when idle it blocks on
the sockets (up to 100 ms at a time, to notice a parent that died), so a lone request starts its
first step as soon as it arrives. The engine exits once every frontend has sent ``Stop`` (after
answering what it holds) or closed its end. A load error is one line on stderr and exit status 2,
which the frontend reports.

Signals: the engine ignores SIGTERM and SIGINT. A signal to the whole process group (systemd's
``KillMode=control-group``, a closing terminal, ``kill -- -PGID``) reaches it with its frontends;
they drain, and it stops when they have, so no admitted request is lost to the signal.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import select
import signal
import socket
import sys
import time
from typing import Any

import msgspec

from ..wire.errors import InvalidArgument
from ..wire.ipc import (
    SOCKET_BUFFER,
    Done,
    Inspect,
    MetricsRequest,
    MetricsText,
    Pause,
    Ready,
    Resume,
    State,
    Stop,
    Submit,
    encode,
    to_engine,
)
from ..wire.logutil import RateLimitedLog
from ..wire.messages import ChunkResult, EngineConfig, EngineRequest, decode_config
from .core import EngineCore

log = logging.getLogger("d3p.engine")
IDLE_POLL_MS = 100


class EngineProcess:
    """The engine's side of one socket per frontend process. Rows are keyed by the frontend that
    sent them (its keys carry its own prefix; a key already in flight is refused), answers go back
    on the socket they came from, and a frontend that closes its end has its rows cancelled."""

    def __init__(self, core: EngineCore, socks: list[socket.socket], parent: int):
        self.core, self.socks, self.parent = core, socks, parent
        self.open = set(range(len(socks)))  # connections whose frontend has neither stopped nor closed
        self.owner: dict[str, tuple[int, str]] = {}  # row key -> (connection, policy)
        self.paused = False
        self.limited = RateLimitedLog(log)

    @property
    def stopping(self) -> bool:
        return not self.open

    def handle(self, conn: int, *frames: bytes) -> None:
        """Act on frames that arrived together from one frontend. The rows of all their ``Submit``
        messages are admitted at once (one screening pass per policy), then their cancels applied."""
        rows: list[EngineRequest] = []
        cancels: list[tuple[str, str]] = []
        for frame in frames:
            try:
                msg = to_engine.decode(frame)
            except (msgspec.DecodeError, msgspec.ValidationError) as e:
                self.limited.warning("malformed", f"refused a malformed IPC frame ({len(frame)} bytes): {e}")
                continue
            if isinstance(msg, Submit):
                rows += msg.rows
                cancels += msg.cancels
            elif isinstance(msg, Stop):
                self.open.discard(conn)
                self.paused = False
            elif isinstance(msg, Pause | Resume):
                self.paused = isinstance(msg, Pause)
            elif isinstance(msg, Inspect):
                states = {n: r.held_rows for n, r in self.core.runners.items()}
                self._send(conn, State(msg.id, self.core.scheduler.inflight, states, self.paused))
            elif isinstance(msg, MetricsRequest):
                self.core.flush_metrics()
                self._send(conn, MetricsText(msg.id, self.core.metrics.exposition().decode()), what="metrics")
        if rows:
            self._admit(conn, rows)
        for policy, key in cancels:
            if self.owner.get(key, (None, ""))[0] == conn:  # a frontend cancels only its own rows
                self.core.cancel(policy, key)

    def _admit(self, conn: int, rows: list[EngineRequest]) -> None:
        refused: list[ChunkResult] = []
        fresh = []
        for r in rows:
            if r.key in self.owner:  # a frontend's bug: never let two rows share an answer
                refused.append(ChunkResult.failed(r, InvalidArgument("key", f"{r.key!r} is already in flight")))
                self.limited.warning("duplicate-key", f"refused row key {r.key!r}: already in flight")
                continue
            self.owner[r.key] = (conn, r.policy)
            fresh.append(r)
        for answer in self.core.admit(fresh):
            del self.owner[answer.key]
            refused.append(answer)
        if refused:
            self._send(conn, Done(refused))

    def _answer(self, answers: list[ChunkResult]) -> bool:
        """Send a step's answers, one ``Done`` per frontend; False if one cannot be sent."""
        by_conn: dict[int, list[ChunkResult]] = {}
        for a in answers:
            conn, _ = self.owner.pop(a.key, (-1, ""))
            if conn >= 0:
                by_conn.setdefault(conn, []).append(a)
        for conn, out in by_conn.items():
            if self.socks[conn].fileno() >= 0 and not self._send(conn, Done(out)):
                return False
        return True

    def _send(self, conn: int, msg: Any, what: str = "") -> bool:
        try:
            self.socks[conn].send(encode(msg))
            return True
        except OSError as e:
            if what == "metrics" and e.errno == errno.EMSGSIZE:  # the frontend's wait times out
                self.limited.warning("metrics-size", f"engine metrics not sent: {e}")
                return True
            log.error("cannot answer frontend %d (%s)", conn, e)
            return False

    def _closed(self, conn: int) -> None:
        """A frontend closed its end: its rows are cancelled and its socket forgotten."""
        self.open.discard(conn)
        self.socks[conn].close()
        for key, (c, policy) in list(self.owner.items()):
            if c == conn:
                self.core.cancel(policy, key)

    def run(self) -> None:
        poller = select.poll()
        fds = {}
        for conn, sock in enumerate(self.socks):
            poller.register(sock, select.POLLIN)
            fds[sock.fileno()] = conn
        while True:
            busy = self.core.has_work() and not self.paused
            events = poller.poll(0 if busy else IDLE_POLL_MS)
            for fd, _ in events:
                conn = fds[fd]
                frames, closed = [], False
                while True:  # drain everything that arrived before this step
                    try:
                        frame = self.socks[conn].recv(SOCKET_BUFFER, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        break
                    except OSError:
                        frame = b""
                    if not frame:
                        closed = True
                        break
                    frames.append(frame)
                if frames:
                    self.handle(conn, *frames)
                if closed:
                    poller.unregister(fd)
                    del fds[fd]
                    self._closed(conn)
                    if not fds:
                        log.error("every frontend closed its end of the socket: exiting")
                        return
            if not events and not busy and os.getppid() != self.parent:
                log.error("the process that started the engine is gone: exiting")
                return
            if not self.core.has_work() or self.paused:
                self.core.flush_metrics()  # idle: the histograms catch up off any request's path
                if self.stopping and not self.core.has_work():
                    return
                continue
            plan = self.core.schedule()
            answers = self.core.update(plan, self.core.execute(plan))
            if answers and not self._answer(answers):
                log.error("exiting: a frontend cannot be answered")
                return


def load_core(cfg: EngineConfig) -> EngineCore:
    """Load and warm every policy of ``cfg`` into an engine core (either layout); raises ValueError
    naming the policy that failed."""
    import torch

    from d3p_policy import CheckpointError, resolve_device

    from .metrics import EngineMetrics
    from .runner import PolicyRunner

    torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    runners = {}
    for name, path in cfg.policies.items():
        try:
            runners[name] = PolicyRunner(name, path, device=device)
        except (CheckpointError, ValueError, OSError) as e:
            raise ValueError(f"policy {name}: {e}") from None
        log.info("loaded policy %s from %s on %s (sha256 %s…)", name, path, device, runners[name].digest[:12])
    for r in runners.values():
        r.warmup()
    return EngineCore(runners, cfg.max_batch_size, cfg.max_inflight, EngineMetrics(), cfg.slo_p99_ms, cfg.obs_bound)


def main(argv: list[str] | None = None) -> int:
    # The group's SIGTERM / SIGINT reach the frontends too: they drain, then stop the engine.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    cfg = decode_config((argv or sys.argv[1:])[0])
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s[engine]: %(message)s")
    try:
        core = load_core(cfg)
    except (ValueError, OSError) as e:
        print(f"d3p-server: {e}", file=sys.stderr, flush=True)
        return 2
    socks = [socket.socket(fileno=fd) for fd in cfg.fds]
    proc = EngineProcess(core, socks, cfg.parent)
    manifests, descriptions = core.describe()
    ready = encode(Ready(os.getpid(), {n: json.dumps(m) for n, m in manifests.items()}, descriptions))
    for sock in socks:
        sock.setblocking(True)
        sock.send(ready)
    t0 = time.monotonic()
    log.info("engine process %d ready (%d policies, %d frontends)", os.getpid(), len(core.runners), len(socks))
    proc.run()
    log.info("engine process %d stopping after %.0f s", os.getpid(), time.monotonic() - t0)
    for sock in socks:
        sock.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
