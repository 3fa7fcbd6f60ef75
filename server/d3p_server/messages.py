"""What crosses between the transports and the engine: a validated request and its answer.
Plain data (numpy, no torch), so the request path can be imported without the engine."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EngineRequest:
    """A validated request, transport-independent."""

    policy: str
    obs: bytes  # (obs_dim,) float32 little-endian, keys concatenated in the policy's order
    mode: str  # "d3p" | "fixed" | "cp"
    steps: int
    min_nfe: int = 0
    max_nfe: int = 0
    seed: int | None = None
    request_id: str = ""
    timeout_s: float | None = None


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
