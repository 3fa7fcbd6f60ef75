"""One stream's Falcon history, held by the transport that holds the stream (numpy, no torch).

Falcon (``d3p_policy.falcon``) continues each chain from a partly denoised chunk of an earlier one,
so it needs the stream's past. A ``StreamAct`` call or an openpi websocket connection keeps one
``FalconHistory``: the chunks the last ``history`` chains passed through and the last clean chunk
(the reference). Each request sends them to the engine with the row (``FalconPrior``); the engine
selects, denoises, and answers with the new chain's trail, which ``record`` keeps. The engine holds
no per-stream state, so nothing outlives a stream: its history goes when its handler returns.

Bounded in memory (``history`` chains of at most N − 1 chunks) and in time: a history older than
``ttl_s``, or from another policy, is dropped before it is used (a robot that paused has moved on).
"""

from __future__ import annotations

import time
from collections import deque

from ..wire.messages import ChunkResult, FalconPrior


class FalconHistory:
    def __init__(self, history: int = 2, ttl_s: float = 2.0, clock=time.monotonic):
        if history < 1 or ttl_s <= 0:
            raise ValueError("history must be >= 1 and ttl_s > 0")
        self.history, self.ttl_s, self.clock = history, ttl_s, clock
        self.policy = ""
        self.reference = b""
        self._chains: deque[tuple[list[int], bytes]] = deque(maxlen=history)  # newest first: (levels, chunks)
        self._updated = 0.0

    def clear(self) -> None:
        self._chains.clear()
        self.reference = b""

    def prior(self, policy: str, epsilon: float, kappa: float) -> FalconPrior:
        """What the next request of this stream to ``policy`` takes to the engine."""
        if policy != self.policy or self.clock() - self._updated > self.ttl_s:
            self.clear()
            self.policy = policy
        if not self.reference:
            return FalconPrior(epsilon, kappa)
        levels = [lv for chain, _ in self._chains for lv in chain]
        return FalconPrior(epsilon, kappa, self.reference, b"".join(chunks for _, chunks in self._chains), levels)

    def record(self, result: ChunkResult) -> None:
        """Keep a Falcon answer's trail: its intermediate chunks (levels > 0) and its clean chunk."""
        if result.mode != "falcon" or not result.trail_levels or result.trail_levels[-1] != 0:
            return
        n = len(result.trail_levels)
        size = len(result.trail) // n
        self.policy = result.policy
        self._chains.appendleft((result.trail_levels[:-1], result.trail[: size * (n - 1)]))
        self.reference = result.trail[size * (n - 1) :]
        self._updated = self.clock()
