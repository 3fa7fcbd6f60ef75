"""The frontend <-> engine-process wire: msgspec/msgpack messages over a Unix SOCK_SEQPACKET pair.

No pickle: every message is one of the Structs below, decoded against its type (a malformed frame
is refused, never executed). Rows travel as ``messages.EngineRequest`` and answers as
``messages.ChunkResult``, the same types the in-process engine takes and gives.

    frontend  ──Submit / Stop / MetricsRequest / Pause / Resume / Inspect──▶  engine process
              ◀──Ready / Done / MetricsText / State─────────────────────────

The launcher (``launch.spawn_engine``) makes one socket pair per frontend and starts the engine
process with the other ends (``pass_fds``). The kernel keeps each message whole and in order.
Submissions made in one event-loop iteration go out as one ``Submit``; every engine step's answers
come back as one ``Done``, so the IPC cost is per step and per loop iteration, not per row. The
frontend's side of the socket is ``remote.ProcessEngine``; the engine's is ``engine.process``.
"""

from __future__ import annotations

import socket

import msgspec

from .messages import ChunkResult, EngineRequest

SOCKET_BUFFER = 4 << 20  # bytes each way; also the largest message (a Done of 64 rows is ~40 KB)


class Submit(msgspec.Struct, tag="submit", array_like=True):
    rows: list[EngineRequest]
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


class Done(msgspec.Struct, tag="done", array_like=True):
    rows: list[ChunkResult]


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


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """One frontend's link to the engine: a Unix SOCK_SEQPACKET pair with room for large steps."""
    pair = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in pair:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
    return pair
