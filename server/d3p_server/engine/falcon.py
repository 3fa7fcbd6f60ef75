"""Falcon in the engine: a row continues from a partly denoised chunk of its stream's earlier
chains. The stream's history is the frontend's (``frontend.streams.FalconHistory``); each row
brings it as a ``FalconPrior``. On a row's first step the selection runs (one forward over every
new row's candidates, counted in its NFE); as the row steps, the chunks it passes are kept, and its
answer carries them (the trail), which the frontend keeps for the stream's next request.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from d3p_policy.falcon import choose, estimate_distances

from ..wire.messages import FalconPrior
from .modes import ModeHooks


class FalconHooks(ModeHooks):
    def __init__(self, runner):
        super().__init__(runner)
        self._trails: dict[str, list[tuple[int, torch.Tensor]]] = {}  # key -> the chunks its chain passed

    def misfit(self, prior: Any) -> str:
        if not isinstance(prior, FalconPrior):
            return "mode 'falcon' without a Falcon prior"
        r = self.runner
        chunk = 4 * r.policy.spec.horizon_steps * r.policy.spec.action_dim
        if not (math.isfinite(prior.epsilon) and prior.epsilon >= 0 and math.isfinite(prior.kappa) and prior.kappa > 0):
            return f"falcon epsilon {prior.epsilon} must be >= 0 and kappa {prior.kappa} > 0"
        if len(prior.reference) not in (0, chunk) or len(prior.candidates) != chunk * len(prior.levels):
            return f"falcon prior of {len(prior.reference)} + {len(prior.candidates)} bytes for {len(prior.levels)} chunks of {chunk}"
        if (not prior.reference and prior.levels) or any(not 1 <= lv < r.num_levels for lv in prior.levels):
            return f"falcon candidates at levels {prior.levels[:10]} (they must lie in 1..{r.num_levels - 1}, with a reference)"
        return ""

    def prepare(self, rows: list, obs: torch.Tensor, x: torch.Tensor) -> dict[str, int]:
        """The selection for new rows whose stream has history, one forward over all their
        candidates: each candidate's Tweedie estimate against its stream's reference, the ones within
        epsilon drawn with probability ∝ exp(−level / kappa). A chosen chunk replaces the row's noise
        in ``x``; returns each such row's start level (the top level when none qualified)."""
        r = self.runner
        spec = r.policy.spec
        shape = (spec.horizon_steps, spec.action_dim)
        picks = [(i, row) for i, row in enumerate(rows) if row.prior.levels]
        if not picks:
            return {}
        cands = [torch.frombuffer(bytearray(row.prior.candidates), dtype=torch.float32).reshape(-1, *shape) for _, row in picks]
        sizes = [c.shape[0] for c in cands]
        xc = torch.cat(cands).to(r.device)
        lv = torch.tensor([lv for _, row in picks for lv in row.prior.levels], dtype=torch.int64, device=r.device)
        oc = torch.cat([obs[i].expand(n, -1) for (i, _), n in zip(picks, sizes)])
        refs = torch.cat(
            [
                torch.frombuffer(bytearray(row.prior.reference), dtype=torch.float32).reshape(1, *shape).expand(n, *shape)
                for (_, row), n in zip(picks, sizes)
            ]
        ).to(r.device)
        dist = estimate_distances(r.policy.model, r.tables, oc, xc, lv, refs).cpu()
        starts: dict[str, int] = {}
        at = 0
        for (i, row), n in zip(picks, sizes):
            gen = torch.Generator().manual_seed(int(row.seed)) if row.seed is not None else r.noise
            pick = choose(dist[at : at + n], lv[at : at + n], row.prior.epsilon, row.prior.kappa, gen)
            starts[row.key] = r.num_levels if pick is None else int(lv[at + pick])
            if pick is not None:
                x[i] = xc[at + pick]
            at += n
        return starts

    def after_step(self, rows: list, x: torch.Tensor, next_levels: list[int]) -> dict[str, dict[str, Any]]:
        """Keep the chunk each row just reached; a row that reached level 0 leaves with its trail,
        the chunks it passed and its clean chunk, normalised float32 bytes."""
        out: dict[str, dict[str, Any]] = {}
        for i, row in enumerate(rows):
            j = next_levels[i]
            trail = self._trails.setdefault(row.key, [])
            trail.append((j, x[i].clamp(-1, 1) if j == 0 else x[i].clone()))
            if j == 0:
                del self._trails[row.key]
                chunks = torch.stack([c for _, c in trail]).cpu().numpy().astype("<f4").tobytes()
                out[row.key] = {"trail_levels": [lv for lv, _ in trail], "trail": chunks}
        return out

    def forget(self, keys: set[str]) -> None:
        for k in keys:
            self._trails.pop(k, None)
