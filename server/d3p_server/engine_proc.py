"""The engine process: ``EngineCore`` fed over one socket pair per frontend process. It is started
by the frontend (``ipc.EngineClient``) or, with ``--frontends N``, by the supervisor, which pass the
sockets' descriptors in the config.

    python -m d3p_server.engine_proc CONFIG_JSON

The loop: drain every message waiting on the sockets, run one step, send that step's answers as one
``Done`` per frontend. While rows are in flight it polls without sleeping; when idle it blocks on
the sockets (up to 100 ms at a time, to notice a parent that died), so a lone request starts its
first step as soon as it arrives. The engine exits once every frontend has sent ``Stop`` (after
answering what it holds) or closed its end. A load error is one line on stderr and exit status 2,
which the frontend reports.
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
import numpy as np

from .core import Answer, EngineCore
from .errors import InvalidArgument, ServerError
from .ipc import (
    SOCKET_BUFFER,
    Done,
    Inspect,
    MetricsRequest,
    MetricsText,
    Pause,
    Ready,
    Resume,
    RowIn,
    RowOut,
    State,
    Stop,
    Submit,
    encode,
    to_engine,
)
from .logutil import RateLimitedLog
from .messages import EngineRequest, FalconPrior
from .metrics import EngineMetrics
from .runner import PolicyRunner

log = logging.getLogger("d3p.engine")
IDLE_POLL_MS = 100


def _row_out(a: Answer) -> RowOut:
    r = a.result
    if r is None:
        assert a.error is not None
        return RowOut(
            a.row.key, a.error.status, str(a.error), a.row.policy, a.row.mode, a.row.request_id, nfe=a.row.nfe, levels=list(a.row.levels)
        )
    actions = np.ascontiguousarray(r.actions, dtype="<f4")
    return RowOut(
        a.row.key, "ok", "", r.policy, r.mode, r.request_id, actions=actions.tobytes(), shape=(int(actions.shape[0]), int(actions.shape[1])),
        nfe=r.nfe, levels=r.levels, act_steps=r.act_steps, checkpoint_digest=r.checkpoint_digest, queue_ms=r.queue_ms,
        compute_ms=r.compute_ms, total_ms=r.total_ms, nfe_cap=r.nfe_cap, trail_levels=r.trail_levels, trail=r.trail,
    )  # fmt: skip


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
        rows: list[RowIn] = []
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

    def _admit(self, conn: int, rows: list[RowIn]) -> None:
        refused: dict[str, ServerError] = {}
        arrivals = []
        for r in rows:
            if r.key in self.owner:  # a frontend's bug: never let two rows share an answer
                refused[r.key] = InvalidArgument("key", f"{r.key!r} is already in flight")
                self.limited.warning("duplicate-key", f"refused row key {r.key!r}: already in flight")
                continue
            self.owner[r.key] = (conn, r.policy)
            arrivals.append(
                (
                    r.key,
                    EngineRequest(
                        r.policy,
                        r.obs,
                        r.mode,
                        r.steps,
                        r.min_nfe,
                        r.max_nfe,
                        r.seed,
                        r.request_id,
                        r.timeout_s,
                        None if r.falcon is None else FalconPrior(**msgspec.structs.asdict(r.falcon)),
                    ),
                    r.arrival,
                )  # fmt: skip
            )
        for key, error in self.core.admit(arrivals):
            del self.owner[key]
            refused[key] = error
        if refused:
            out = [
                RowOut(r.key, refused[r.key].status, str(refused[r.key]), r.policy, r.mode, r.request_id) for r in rows if r.key in refused
            ]
            self._send(conn, Done(out))

    def _answer(self, answers: list[Answer]) -> bool:
        """Send a step's answers, one ``Done`` per frontend; False if one cannot be sent."""
        by_conn: dict[int, list[RowOut]] = {}
        for a in answers:
            conn, _ = self.owner.pop(a.row.key, (-1, ""))
            if conn >= 0:
                by_conn.setdefault(conn, []).append(_row_out(a))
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


def main(argv: list[str] | None = None) -> int:
    cfg = json.loads((argv or sys.argv[1:])[0])
    # Ctrl-C reaches the whole process group: the frontends drain and then stop the engine.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=cfg.get("log_level", "info").upper(), format="%(asctime)s %(levelname)s %(name)s[engine]: %(message)s")
    try:
        import torch

        from d3p_policy import CheckpointError, resolve_device

        torch.set_num_threads(int(cfg.get("threads", 1)))
        device = resolve_device(cfg.get("device", "auto"))
        runners = {}
        for name, path in cfg["policies"].items():
            try:
                runners[name] = PolicyRunner(name, path, device=device)
            except (CheckpointError, ValueError, OSError) as e:
                raise ValueError(f"policy {name}: {e}") from None
            log.info("loaded policy %s from %s on %s (sha256 %s…)", name, path, device, runners[name].digest[:12])
        for r in runners.values():
            r.warmup()
    except (CheckpointError, ValueError, OSError) as e:
        print(f"d3p-server: {e}", file=sys.stderr, flush=True)
        return 2
    core = EngineCore(
        runners,
        int(cfg["max_batch_size"]),
        int(cfg["max_inflight"]),
        EngineMetrics(),
        cfg.get("slo_p99_ms"),
        float(cfg.get("obs_bound", 20.0)),
    )
    socks = [socket.socket(fileno=int(fd)) for fd in cfg["fds"]]
    proc = EngineProcess(core, socks, int(cfg["parent"]))
    ready = encode(
        Ready(os.getpid(), {n: json.dumps(r.manifest) for n, r in runners.items()}, {n: r.description for n, r in runners.items()})
    )
    for sock in socks:
        sock.setblocking(True)
        sock.send(ready)
    t0 = time.monotonic()
    log.info("engine process %d ready (%d policies, %d frontends)", os.getpid(), len(runners), len(socks))
    proc.run()
    log.info("engine process %d stopping after %.0f s", os.getpid(), time.monotonic() - t0)
    for sock in socks:
        sock.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
