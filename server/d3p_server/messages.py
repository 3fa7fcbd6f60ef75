"""What crosses between the transports and the engine: a validated request and its answer.
Plain data (numpy, no torch), so the request path can be imported without the engine."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FalconPrior:
    """What a Falcon row brings from its stream's history (``falcon.FalconHistory``): the reference
    chunk and the buffered partly denoised chunks, normalised float32 bytes. Empty on a stream's
    first chunk (the chain then starts from noise, with no selection to count)."""

    epsilon: float
    kappa: float
    reference: bytes = b""  # (Tp, Da)
    candidates: bytes = b""  # (M, Tp, Da), newest chain first
    levels: list[int] = field(default_factory=list)  # (M,) each candidate's level, in 1..N-1


@dataclass
class EngineRequest:
    """A validated request, transport-independent."""

    policy: str
    obs: bytes  # (obs_dim,) float32 little-endian, keys concatenated in the policy's order
    mode: str  # "d3p" | "fixed" | "cp" | "falcon"
    steps: int
    min_nfe: int = 0
    max_nfe: int = 0
    seed: int | None = None
    request_id: str = ""
    timeout_s: float | None = None
    falcon: FalconPrior | None = None  # mode "falcon" only


@dataclass
class ChunkResult:
    """One answered request: its chunk and what it cost."""

    request_id: str
    policy: str
    mode: str
    actions: np.ndarray  # (Tp, Da)
    nfe: int
    levels: list[int]
    act_steps: int
    checkpoint_digest: str
    queue_ms: float
    compute_ms: float
    total_ms: float
    nfe_cap: int = 0  # the latency objective's cap on this chain's NFE (0 = none)
    # mode "falcon": the chunks the chain passed through, (len(trail_levels), Tp, Da) normalised
    # float32 bytes, ending with the clean chunk at level 0 (the stream's next reference)
    trail_levels: list[int] = field(default_factory=list)
    trail: bytes = b""
