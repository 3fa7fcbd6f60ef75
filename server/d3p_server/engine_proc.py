"""The engine process: ``EngineCore`` fed from ZeroMQ, started by the frontend (``ipc.EngineClient``).

    python -m d3p_server.engine_proc CONFIG_JSON

The loop: drain every message waiting on the input socket, run one step, send that step's answers
as one ``Done``. While rows are in flight it polls without sleeping; when idle it blocks on the
socket (up to 100 ms at a time, to notice a parent that died), so a lone request starts its first
step as soon as it arrives. A load error is one line on stderr and exit status 2, which the
frontend reports.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time

import msgspec
import numpy as np
import zmq
from prometheus_client import generate_latest

from .core import Answer, EngineCore
from .ipc import Done, MetricsRequest, MetricsText, Ready, RowIn, RowOut, Stop, Submit, encode, to_engine
from .logutil import RateLimitedLog
from .messages import EngineRequest
from .metrics import Metrics
from .runner import PolicyRunner
from .scheduler import QueueFull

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
    def __init__(self, core: EngineCore, pull: zmq.Socket, push: zmq.Socket, parent: int):
        self.core, self.pull, self.push, self.parent = core, pull, push, parent
        self.stopping = False
        self.limited = RateLimitedLog(log)

    def handle(self, frame: bytes) -> None:
        try:
            msg = to_engine.decode(frame)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            self.limited.warning("malformed", f"refused a malformed IPC frame ({len(frame)} bytes): {e}")
            return
        if isinstance(msg, Submit):
            refused = []
            for row in msg.rows:
                try:
                    self.core.add(self._row(row))
                except QueueFull as e:  # the frontend checks first; never trust it blindly
                    refused.append(RowOut(row.key, "resource_exhausted", str(e), row.policy, row.mode, row.request_id))
                except (KeyError, ValueError) as e:
                    refused.append(RowOut(row.key, "invalid_argument", f"request: {e.args[0]}", row.policy, row.mode, row.request_id))
            for policy, key in msg.cancels:
                self.core.cancel(policy, key)
            if refused:
                self.push.send(encode(Done(refused)))
        elif isinstance(msg, Stop):
            self.stopping = True
        elif isinstance(msg, MetricsRequest):
            self.push.send(encode(MetricsText(msg.id, generate_latest(self.core.metrics.registry).decode())))

    def _row(self, r: RowIn):
        if r.policy not in self.core.runners:
            raise KeyError(f"no policy {r.policy!r}")
        obs = np.frombuffer(r.obs, dtype="<f4")
        runner = self.core.runners[r.policy]
        if obs.size != runner.obs_dim or r.mode not in ("d3p", "fixed") or not 1 <= r.steps <= runner.num_levels:
            raise ValueError(f"row {r.key}: observation of {obs.size} values, mode {r.mode!r}, steps {r.steps} do not fit {r.policy}")
        req = EngineRequest(r.policy, obs, r.mode, r.steps, r.min_nfe, r.max_nfe, r.seed, r.request_id, r.timeout_s)
        return self.core.row_for(r.key, req, r.arrival)

    def run(self) -> None:
        poller = zmq.Poller()
        poller.register(self.pull, zmq.POLLIN)
        while True:
            busy = self.core.has_work()
            if poller.poll(0 if busy else IDLE_POLL_MS):
                while True:  # drain everything that arrived before this step
                    try:
                        self.handle(self.pull.recv(zmq.NOBLOCK))
                    except zmq.Again:
                        break
            elif not busy and os.getppid() != self.parent:
                log.error("the frontend process is gone: exiting")
                return
            if not self.core.has_work():
                if self.stopping:
                    return
                continue
            plan = self.core.schedule()
            answers = self.core.update(plan, self.core.execute(plan))
            if answers:
                self.push.send(encode(Done([_row_out(a) for a in answers])), copy=False)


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
            runners[name] = PolicyRunner(name, path, device=device)
            log.info("loaded policy %s from %s on %s (sha256 %s…)", name, path, device, runners[name].digest[:12])
        for r in runners.values():
            r.warmup()
    except (CheckpointError, ValueError, OSError) as e:
        print(f"d3p-server: {e}", file=sys.stderr, flush=True)
        return 2
    core = EngineCore(runners, int(cfg["max_batch_size"]), int(cfg["max_inflight"]), Metrics(), cfg.get("slo_p99_ms"))
    ctx = zmq.Context()
    pull, push = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
    for s in (pull, push):
        s.setsockopt(zmq.LINGER, 1000)
    pull.connect(cfg["in"])
    push.connect(cfg["out"])
    proc = EngineProcess(core, pull, push, int(cfg["parent"]))
    push.send(
        encode(Ready(os.getpid(), {n: json.dumps(r.manifest) for n, r in runners.items()}, {n: r.description for n, r in runners.items()}))
    )
    t0 = time.monotonic()
    log.info("engine process %d ready (%d policies)", os.getpid(), len(runners))
    proc.run()
    log.info("engine process %d stopping after %.0f s", os.getpid(), time.monotonic() - t0)
    pull.close()
    push.close()
    ctx.term()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
