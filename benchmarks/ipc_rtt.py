"""The frontend ↔ engine hop, in isolation: the round trip of a 200-byte message between two
processes when the receiver is blocked as the message is sent (as it is at one client), over a
Unix SOCK_SEQPACKET socket pair (what ``d3p_server.wire.ipc`` uses) and, when pyzmq is installed, over
ZeroMQ PUSH/PULL pairs on ``ipc://`` (what it used before).

    .venv/bin/python benchmarks/ipc_rtt.py --calls 2000 --gap-ms 2

Each side alternates twice; prints p50 and p99 per run.
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import time
from collections.abc import Callable

MESSAGE = b"x" * 200


def socketpair_rtts(calls: int, gap_s: float) -> list[float]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    pid = os.fork()
    if pid == 0:  # the echoing side: blocked in recv between messages
        a.close()
        while (m := b.recv(65536)) != b"stop":
            b.send(m)
        os._exit(0)
    b.close()
    rtts = []
    for i in range(calls + 100):
        time.sleep(gap_s)
        t0 = time.perf_counter()
        a.send(MESSAGE)
        a.recv(65536)
        if i >= 100:
            rtts.append(time.perf_counter() - t0)
    a.send(b"stop")
    os.waitpid(pid, 0)
    return rtts


def zmq_rtts(calls: int, gap_s: float) -> list[float]:
    import zmq

    d = tempfile.mkdtemp()
    to_child, from_child = f"ipc://{d}/a", f"ipc://{d}/b"
    pid = os.fork()
    if pid == 0:  # the echoing side: blocked in poll between messages
        ctx = zmq.Context()
        pull, push = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
        pull.connect(to_child)
        push.connect(from_child)
        while (m := pull.recv()) != b"stop":
            push.send(m)
        os._exit(0)
    ctx = zmq.Context()
    push, pull = ctx.socket(zmq.PUSH), ctx.socket(zmq.PULL)
    push.bind(to_child)
    pull.bind(from_child)
    rtts = []
    for i in range(calls + 100):
        time.sleep(gap_s)
        t0 = time.perf_counter()
        push.send(MESSAGE)
        pull.recv()
        if i >= 100:
            rtts.append(time.perf_counter() - t0)
    push.send(b"stop")
    os.waitpid(pid, 0)
    return rtts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--gap-ms", type=float, default=2.0, help="idle time before each message (0: back to back)")
    args = ap.parse_args()
    kinds: dict[str, Callable[[int, float], list[float]]] = {"socket pair": socketpair_rtts}
    try:
        import zmq  # noqa: F401

        kinds["zeromq"] = zmq_rtts
    except ImportError:
        print("pyzmq is not installed: socket pair only")
    for _ in range(2):
        for name, fn in kinds.items():
            r = sorted(fn(args.calls, args.gap_ms / 1000))
            print(f"{name:>12}: round trip p50 {1e6 * r[len(r) // 2]:6.0f} µs  p99 {1e6 * r[int(len(r) * 0.99)]:6.0f} µs")


if __name__ == "__main__":
    main()
