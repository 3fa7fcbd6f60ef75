"""``d3p-server --frontends N``: N frontend processes on the same two ports over one engine process.

    supervisor (this process: no transport, no torch)
      ├── engine process     python -m d3p_server.engine.process   one socket pair per frontend
      ├── frontend 0         python -m d3p_server.supervisor 0 FD STATUS_FD     binds the ports
      └── frontend 1..N-1    the same, on frontend 0's ports (SO_REUSEPORT)

The kernel spreads new TCP connections over the frontends; each frontend is the server of
``launch.start_server`` attached to the engine over its own socket pair, counting its requests in
prometheus_client's multiprocess mode so any frontend's ``/metrics`` has the sum of all of them.

Lifecycle: ready (the one ready line on stdout) once the engine has warmed up and every frontend
has bound both ports. SIGTERM or SIGINT, to this process or to the whole process group: every
frontend drains (readiness false, in-flight requests finish), tells the engine it has stopped, and
exits; the engine (which ignores both signals) exits when all have; then this process exits 0. If any of the processes dies, the others are stopped the same way and this
process exits 1, for a supervisor above (systemd, Kubernetes) to restart the whole server.
"""

from __future__ import annotations

import json
import logging
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

from .frontend.metrics import MULTIPROC_ENV
from .launch import drain_on_signals, engine_config, run, spawn_engine, start_server
from .settings import ServerSettings
from .wire.ipc import socket_pair

log = logging.getLogger("d3p.supervisor")
POLL_S = 0.1


class _Child:
    def __init__(self, name: str, proc: subprocess.Popen, status_fd: int | None = None):
        self.name, self.proc, self.status_fd = name, proc, status_fd


def supervise(settings: ServerSettings) -> int:
    """Run the server as N frontends over one engine until a signal or a death; the exit status."""
    n = settings.frontends
    metrics_dir = tempfile.mkdtemp(prefix="d3p-metrics-")
    pairs = [socket_pair() for _ in range(n)]
    engine = _Child("engine", spawn_engine(engine_config(settings), [theirs for _, theirs in pairs]))
    for _, theirs in pairs:
        theirs.close()
    children = [engine]
    stop = {"requested": False}

    def on_signal(signum, _frame) -> None:
        stop["requested"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    env = {**os.environ, MULTIPROC_ENV: metrics_dir}

    def stop_all() -> int:
        for ours, _ in pairs:  # the engine sees frontends that never started as closed
            ours.close()
        return _stop_all(children, settings)

    try:
        first = _start_frontend(0, settings, pairs[0][0], env)
        children.append(first)
        ports = _wait_ready(first, children, stop)
        if ports is None:
            return stop_all() or 2
        shared = settings.model_copy(update={"grpc_port": ports["grpc"], "http_port": ports["http"]})
        rest = [_start_frontend(i, shared, pairs[i][0], env) for i in range(1, n)]
        children += rest
        for child in rest:
            if _wait_ready(child, children, stop) is None:
                return stop_all() or 2
        pids = " ".join(str(c.proc.pid) for c in children[1:])
        print(
            f"d3p-server ready: grpc :{ports['grpc']}  http :{ports['http']}  frontends {n} (pids {pids})  engine pid {engine.proc.pid}",
            flush=True,
        )
        while not stop["requested"]:
            dead = next((c for c in children if c.proc.poll() is not None), None)
            if dead is not None:
                log.error("%s (pid %d) exited with %d: stopping the server", dead.name, dead.proc.pid, dead.proc.returncode)
                stop_all()
                return 1
            time.sleep(POLL_S)
        log.info("stopping: draining %d frontends", n)
        return 1 if stop_all() else 0
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        for c in children:
            if c.proc.poll() is None:
                c.proc.kill()
        for ours, _ in pairs:
            ours.close()
        shutil.rmtree(metrics_dir, ignore_errors=True)


def _start_frontend(index: int, settings: ServerSettings, sock: socket.socket, env: dict[str, str]) -> _Child:
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen(
        [sys.executable, "-m", "d3p_server.supervisor", str(index), str(sock.fileno()), str(write_fd), str(os.getpid())],
        stdin=subprocess.PIPE,
        env=env,
        pass_fds=(sock.fileno(), write_fd),
    )
    os.close(write_fd)
    sock.close()  # its copy lives in the frontend now: when that exits, the engine sees the socket close
    assert proc.stdin is not None
    proc.stdin.write(settings.model_dump_json().encode())  # the token stays off the command line
    proc.stdin.close()
    return _Child(f"frontend {index}", proc, read_fd)


def _wait_ready(child: _Child, children: list[_Child], stop: dict) -> dict | None:
    """The ports a frontend reports once it is serving; None if it, or another process, died first."""
    assert child.status_fd is not None
    data = b""
    try:
        while not stop["requested"]:
            if any(c.proc.poll() is not None for c in children):
                return None
            readable, _, _ = select.select([child.status_fd], [], [], POLL_S)
            if readable:
                chunk = os.read(child.status_fd, 4096)
                if not chunk:
                    return json.loads(data) if data.strip() else None
                data += chunk
        return None
    finally:
        os.close(child.status_fd)
        child.status_fd = None


def _stop_all(children: list[_Child], settings: ServerSettings) -> int:
    """SIGTERM every frontend (each drains), then wait for them and for the engine, which exits once
    all of them have stopped. Returns the first non-zero exit status (0 if none)."""
    for c in children[1:]:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + settings.drain_timeout_s + 30
    for c in children[1:] + children[:1]:
        try:
            c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.error("%s (pid %d) did not stop: killing it", c.name, c.proc.pid)
            c.proc.kill()
            c.proc.wait()
    return next((c.proc.returncode for c in children if c.proc.returncode), 0)


# --- a frontend process ---------------------------------------------------------------------------
def frontend_main(argv: list[str]) -> int:
    """``python -m d3p_server.supervisor INDEX ENGINE_FD STATUS_FD SUPERVISOR_PID``, settings as JSON
    on stdin. Serves until SIGTERM, then writes nothing more and exits with the server's status."""
    index, fd, status_fd, parent = (int(a) for a in argv)
    settings = ServerSettings.model_validate_json(sys.stdin.buffer.read())
    fmt = f"%(asctime)s %(levelname)s %(name)s[frontend {index}]: %(message)s"
    logging.basicConfig(level=settings.log_level.upper(), format=fmt)
    return run(_frontend(settings, socket.socket(fileno=fd), index, status_fd, parent))


async def _frontend(settings: ServerSettings, sock: socket.socket, index: int, status_fd: int, parent: int) -> int:
    import asyncio

    try:
        server = await start_server(settings, engine_sock=sock, index=index)
    except (ValueError, OSError) as e:
        print(f"d3p-server: frontend {index}: {e}", file=sys.stderr, flush=True)
        return 2
    drain_on_signals(server)
    os.write(status_fd, json.dumps({"grpc": server.grpc_port, "http": server.http_port}).encode())
    os.close(status_fd)

    async def watch_parent() -> None:  # an orphaned frontend must not go on serving
        while os.getppid() == parent:
            await asyncio.sleep(0.5)
        log.error("the supervisor is gone: draining")
        await server.drain_and_stop()

    watcher = asyncio.create_task(watch_parent())
    await server.wait_stopped()
    watcher.cancel()
    return server.exit_code


if __name__ == "__main__":
    raise SystemExit(frontend_main(sys.argv[1:]))
