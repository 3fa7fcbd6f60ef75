"""The engine process: ``EngineCore`` fed over its end of the frontend's socket pair, started by
the frontend (``ipc.EngineClient``), which passes the socket's descriptor in the config.

    python -m d3p_server.engine_proc CONFIG_JSON

The loop: drain every message waiting on the socket, run one step, send that step's answers as one
``Done``. While rows are in flight it polls without sleeping; when idle it blocks on the socket (up
to 100 ms at a time, to notice a parent that died), so a lone request starts its first step as
soon as it arrives. The engine exits when the frontend's end closes. A load error is one line on stderr and exit status 2, which the
frontend reports.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import select
import socket
import sys
import time

import msgspec
import numpy as np
from prometheus_client import generate_latest

from .core import Answer, EngineCore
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
from .messages import EngineRequest
from .metrics import Metrics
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
        compute_ms=r.compute_ms, total_ms=r.total_ms, nfe_cap=r.nfe_cap,
    )  # fmt: skip


class EngineProcess:
    def __init__(self, core: EngineCore, sock: socket.socket, parent: int):
        self.core, self.sock, self.parent = core, sock, parent
        self.stopping = False
        self.paused = False
        self.limited = RateLimitedLog(log)

    def handle(self, *frames: bytes) -> None:
        """Act on frames that arrived together. The rows of all their ``Submit`` messages are
        admitted at once (one screening pass per policy), then their cancels are applied."""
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
                self.stopping, self.paused = True, False
            elif isinstance(msg, Pause | Resume):
                self.paused = isinstance(msg, Pause)
            elif isinstance(msg, Inspect):
                states = {n: r.held_rows for n, r in self.core.runners.items()}
                self.sock.send(encode(State(msg.id, self.core.scheduler.inflight, states, self.paused)))
            elif isinstance(msg, MetricsRequest):
                self.core.flush_metrics()
                try:
                    self.sock.send(encode(MetricsText(msg.id, generate_latest(self.core.metrics.registry).decode())))
                except OSError as e:  # e.g. larger than the socket's buffer: the frontend's wait times out
                    if e.errno != errno.EMSGSIZE:
                        raise
                    self.limited.warning("metrics-size", f"engine metrics not sent: {e}")
        if rows:
            arrivals = [
                (r.key, EngineRequest(r.policy, r.obs, r.mode, r.steps, r.min_nfe, r.max_nfe, r.seed, r.request_id, r.timeout_s), r.arrival)
                for r in rows
            ]
            refused = dict(self.core.admit(arrivals))
            if refused:
                out = [
                    RowOut(r.key, refused[r.key].status, str(refused[r.key]), r.policy, r.mode, r.request_id)
                    for r in rows
                    if r.key in refused
                ]
                self.sock.send(encode(Done(out)))
        for policy, key in cancels:
            self.core.cancel(policy, key)

    def run(self) -> None:
        poller = select.poll()
        poller.register(self.sock, select.POLLIN)
        while True:
            busy = self.core.has_work() and not self.paused
            if poller.poll(0 if busy else IDLE_POLL_MS):
                frames = []
                while True:  # drain everything that arrived before this step
                    try:
                        frame = self.sock.recv(SOCKET_BUFFER, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        break
                    except OSError:
                        frame = b""
                    if not frame:
                        log.error("the frontend closed its end of the socket: exiting")
                        return
                    frames.append(frame)
                self.handle(*frames)
            elif not busy and os.getppid() != self.parent:
                log.error("the frontend process is gone: exiting")
                return
            if not self.core.has_work() or self.paused:
                self.core.flush_metrics()  # idle: the histograms catch up off any request's path
                if self.stopping and not self.core.has_work():
                    return
                continue
            plan = self.core.schedule()
            answers = self.core.update(plan, self.core.execute(plan))
            if answers:
                try:
                    self.sock.send(encode(Done([_row_out(a) for a in answers])))
                except OSError as e:
                    log.error("cannot answer the frontend (%s): exiting", e)
                    return


def main(argv: list[str] | None = None) -> int:
    cfg = json.loads((argv or sys.argv[1:])[0])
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
        runners, int(cfg["max_batch_size"]), int(cfg["max_inflight"]), Metrics(), cfg.get("slo_p99_ms"), float(cfg.get("obs_bound", 20.0))
    )
    sock = socket.socket(fileno=int(cfg["fd"]))
    sock.setblocking(True)
    proc = EngineProcess(core, sock, int(cfg["parent"]))
    sock.send(
        encode(Ready(os.getpid(), {n: json.dumps(r.manifest) for n, r in runners.items()}, {n: r.description for n, r in runners.items()}))
    )
    t0 = time.monotonic()
    log.info("engine process %d ready (%d policies)", os.getpid(), len(runners))
    proc.run()
    log.info("engine process %d stopping after %.0f s", os.getpid(), time.monotonic() - t0)
    sock.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
