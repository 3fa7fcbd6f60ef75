"""What crosses between the frontend and the engine: one request type and one answer type, used
as they are by the frontend, the in-process engine and the engine process's socket (as vLLM v1
carries one ``EngineCoreRequest`` on both sides). msgspec Structs: typed, no pickle, and encoded
to msgpack without a copy field by field. Observations and chunks are raw little-endian float32.
"""

from __future__ import annotations

import msgspec
import numpy as np

from .errors import InvalidArgument, ServerError, error_from


class FalconPrior(msgspec.Struct, array_like=True):
    """What a Falcon row brings from its stream's history (``frontend.streams.FalconHistory``): the
    reference chunk and the buffered partly denoised chunks, normalised float32 bytes. Empty on a
    stream's first chunk (the chain then starts from noise, with no selection to count)."""

    epsilon: float
    kappa: float
    reference: bytes = b""  # (Tp, Da)
    candidates: bytes = b""  # (M, Tp, Da), newest chain first
    levels: list[int] = msgspec.field(default_factory=list)  # (M,) each candidate's level, in 1..N-1


# A row's mode state from its stream, typed per mode (only Falcon has one so far). A new stateful
# mode adds its Struct here and to this union.
ModePrior = FalconPrior


class EngineRequest(msgspec.Struct, array_like=True, kw_only=True):
    """A validated request, transport-independent. The engine client sets ``key`` (unique among
    the engine's rows) and ``arrival`` (``time.monotonic()``: one clock for every process on the
    host) when it submits it."""

    policy: str
    obs: bytes  # (obs_dim,) float32 little-endian, keys concatenated in the policy's order
    mode: str  # a d3p.v1.modes name
    steps: int
    min_nfe: int = 0
    max_nfe: int = 0
    seed: int | None = None
    request_id: str = ""
    timeout_s: float | None = None
    prior: ModePrior | None = None  # mode falcon only
    key: str = ""
    arrival: float = 0.0


class ChunkResult(msgspec.Struct, array_like=True, kw_only=True):
    """One answered request: its chunk and what it cost, or the error that ended it (``status``
    other than "ok"; then only ``message`` and ``field`` say more)."""

    key: str
    request_id: str
    policy: str
    mode: str
    status: str = "ok"  # an errors.OUTCOMES key
    message: str = ""
    field: str = ""  # the offending request field of an InvalidArgument
    actions: bytes = b""  # (Tp, Da) float32, environment units
    shape: tuple[int, int] = (0, 0)
    nfe: int = 0
    levels: list[int] = msgspec.field(default_factory=list)
    act_steps: int = 0
    checkpoint_digest: str = ""
    queue_ms: float = 0.0
    compute_ms: float = 0.0
    total_ms: float = 0.0
    nfe_cap: int = 0  # the latency objective's cap on this chain's NFE (0 = none)
    # mode falcon: the chunks the chain passed through, (len(trail_levels), Tp, Da) normalised
    # float32 bytes, ending with the clean chunk at level 0 (the stream's next reference)
    trail_levels: list[int] = msgspec.field(default_factory=list)
    trail: bytes = b""

    @property
    def chunk(self) -> np.ndarray:
        """The actions as a read-only (Tp, Da) float32 array."""
        return np.frombuffer(self.actions, dtype="<f4").reshape(self.shape)

    def error(self) -> ServerError | None:
        """The error this answer carries, as the server's exception (None for a chunk)."""
        if self.status == "ok":
            return None
        return error_from(self.status, self.message, self.field)

    @classmethod
    def failed(cls, req: EngineRequest, error: ServerError) -> ChunkResult:
        reason = error.reason if isinstance(error, InvalidArgument) else str(error)
        return cls(
            key=req.key,
            request_id=req.request_id,
            policy=req.policy,
            mode=req.mode,
            status=error.status,
            message=reason,
            field=error.field or "",
        )


class EngineConfig(msgspec.Struct, kw_only=True):
    """What the engine needs to start, in either layout; the defaults are written here only. The
    engine process reads it as JSON on its command line."""

    policies: dict[str, str]  # name -> checkpoint directory
    device: str = "auto"
    threads: int = 1
    max_batch_size: int = 64
    max_inflight: int = 256
    log_level: str = "info"
    slo_p99_ms: float | None = None
    obs_bound: float = 20.0
    fds: list[int] = msgspec.field(default_factory=list)  # engine process: one socket per frontend
    parent: int = 0  # engine process: the pid whose death it notices


def encode_config(config: EngineConfig) -> str:
    return msgspec.json.encode(config).decode()


def decode_config(text: str | bytes) -> EngineConfig:
    return msgspec.json.decode(text, type=EngineConfig)
