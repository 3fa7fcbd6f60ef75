"""Falcon (Chen et al., 2025): streaming partial denoising, a training-free way to fewer NFE.

A stream keeps a buffer of the partly denoised chunks its last chains passed through. For a new
observation it evaluates the network once on every buffered chunk (one batched forward, counted as
one NFE, as the paper counts it), forms each one's Tweedie estimate of the clean chunk

    x̂0 = (x_i − √(1 − ᾱ_i) · ε_θ(o_t, x_i, i)) / √ᾱ_i,

and keeps the candidates whose estimate lies within ε of a reference chunk. One of them is drawn
with probability ∝ exp(−i / κ), so lower (more denoised) levels are favoured, and the chain
continues from it with one-level DDIM steps; with no candidate it starts from pure noise at the
top level. Either way the new chain's intermediate chunks refill the buffer.

The reference. Falcon's is the part of the previous chunk that has not been executed yet, aligned
with the start of the new one. This project's policies execute every predicted step (Tp = Ta = 4),
so no such part exists. The reference here is the previous chunk itself — the bet that the next
four actions resemble the last four, which holds in the smooth phases of a task (transport, lift)
and fails where the motion changes (approach to grasp, release), where Falcon then falls back to
the full chain. Distances are RMS over the chunk in normalised action units ([−1, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .networks import DiffusionMLP
from .sampling import ChainResult, denoise_once, initial_noise
from .schedule import NoiseSchedule


@dataclass(frozen=True)
class FalconConfig:
    """A Falcon sampler: 'falcon:EPS' or 'falcon:EPS:KAPPA' (``parse``)."""

    epsilon: float  # threshold on the RMS distance of a candidate's estimate to the reference
    kappa: float = 1.0  # temperature of the choice among candidates: p ∝ exp(−level / κ)
    history: int = 2  # chains whose intermediate chunks stay in the buffer

    def __post_init__(self) -> None:
        if not (math.isfinite(self.epsilon) and self.epsilon >= 0):
            raise ValueError(f"falcon: epsilon must be a number >= 0, got {self.epsilon}")
        if not (math.isfinite(self.kappa) and self.kappa > 0):
            raise ValueError(f"falcon: kappa must be a number > 0, got {self.kappa}")
        if self.history < 1:
            raise ValueError(f"falcon: history must be >= 1, got {self.history}")

    @classmethod
    def parse(cls, text: str) -> FalconConfig:
        """'falcon:0.05' → ε = 0.05, κ = 1; 'falcon:0.05:0.5' → κ = 0.5. ValueError names the bad part."""
        mode, *params = text.split(":")
        if mode != "falcon" or not 1 <= len(params) <= 2:
            raise ValueError(f"sampler must be 'falcon:EPS' or 'falcon:EPS:KAPPA', got {text!r}")
        try:
            values = [float(p) for p in params]
        except ValueError:
            raise ValueError(f"sampler {text!r}: EPS and KAPPA must be numbers") from None
        return cls(values[0], values[1] if len(values) > 1 else 1.0)

    @property
    def name(self) -> str:
        return f"falcon:{self.epsilon:g}" + ("" if self.kappa == 1.0 else f":{self.kappa:g}")


def estimate_distances(
    model: DiffusionMLP,
    tables: tuple[torch.Tensor, torch.Tensor],
    obs: torch.Tensor,
    x: torch.Tensor,
    level: torch.Tensor,
    reference: torch.Tensor,
) -> torch.Tensor:
    """RMS distance (M,) between each candidate's Tweedie estimate of its clean chunk and its
    reference: one network evaluation over the M candidates. obs (M, obs_dim) normalised, x and
    reference (M, Tp, Da), level (M,) in 1..N − 1."""
    level_t, level_ab = tables
    eps = model(x, level_t.to(x.device)[level], obs)
    ab = level_ab.to(x.device)[level].reshape(-1, 1, 1)
    x0 = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1, 1)
    return (x0 - reference).pow(2).flatten(1).mean(dim=1).sqrt()


def choose(dist: torch.Tensor, level: torch.Tensor, epsilon: float, kappa: float, generator: torch.Generator | None) -> int | None:
    """Falcon's draw: among the candidates within ``epsilon``, index i with probability ∝
    exp(−level_i / κ); None when none is within it. dist, level (M,) on any device."""
    ok = torch.nonzero(dist.cpu() <= epsilon).squeeze(-1)
    if ok.numel() == 0:
        return None
    weights = torch.softmax(-level.cpu()[ok].double() / kappa, dim=0)
    return int(ok[int(torch.multinomial(weights, 1, generator=generator))])


class FalconStream:
    """One stream's Falcon state (a control loop's episode, a server stream): the buffer and the
    reference. ``__call__(obs)`` samples the next chunk for one normalised observation (1, obs_dim)."""

    def __init__(self, model: DiffusionMLP, schedule: NoiseSchedule, config: FalconConfig, generator: torch.Generator | None = None):
        if model.config.consistency:
            raise ValueError("falcon streams a diffusion policy's chain; a consistency student samples with cp:K")
        self.model, self.schedule, self.config, self.generator = model, schedule, config, generator
        self._tables = (schedule.level_timesteps(), schedule.level_alpha_bars())
        self._chains: list[list[tuple[torch.Tensor, int]]] = []  # per recent chain: (chunk (Tp, Da), level) for levels N-1..1
        self.reference: torch.Tensor | None = None  # (Tp, Da) the previous chunk, normalised
        self.reused = 0  # chains that started from a buffered chunk

    def reset(self) -> None:
        """Forget the history (a new episode)."""
        self._chains.clear()
        self.reference = None

    @property
    def candidates(self) -> int:
        return sum(len(c) for c in self._chains)

    def select(self, obs: torch.Tensor) -> tuple[torch.Tensor, int] | None:
        """The buffered chunk to continue from and its level, or None (start from noise). One
        network evaluation over all candidates; the caller counts it."""
        pool = [c for chain in self._chains for c in chain]  # newest chain first
        assert pool and self.reference is not None
        x = torch.stack([c[0] for c in pool]).to(obs.device)
        level = torch.tensor([c[1] for c in pool], dtype=torch.int64, device=obs.device)
        ref = self.reference.to(obs.device).expand_as(x)
        dist = estimate_distances(self.model, self._tables, obs.expand(len(pool), -1), x, level, ref)
        pick = choose(dist, level, self.config.epsilon, self.config.kappa, self.generator)
        return None if pick is None else (x[pick], int(level[pick]))

    @torch.inference_mode()
    def __call__(self, obs: torch.Tensor) -> ChainResult:
        if obs.shape[0] != 1:
            raise ValueError(f"a Falcon stream samples one observation at a time, got a batch of {obs.shape[0]}")
        cfg = self.model.config
        n = self.schedule.num_levels
        nfe = 0
        start = None
        if self.reference is not None and self.candidates:
            start = self.select(obs)
            nfe += 1  # the selection's evaluation
        if start is None:
            x, level = initial_noise(1, cfg.horizon_steps, cfg.action_dim, self.generator).to(obs.device), n
        else:
            x, level = start[0][None].clone(), start[1]
            self.reused += 1
        visited = [level]
        passed: list[tuple[torch.Tensor, int]] = []
        while level > 0:
            lv = torch.tensor([level], dtype=torch.int64, device=obs.device)
            x = denoise_once(self.model, self._tables, obs, x, lv, lv - 1)
            level -= 1
            nfe += 1
            visited.append(level)
            if level > 0:
                passed.append((x[0].clone(), level))
        self._chains = [passed, *self._chains][: self.config.history]
        self.reference = x[0].clamp(-1, 1).clone()
        return ChainResult(actions=x, nfe=torch.tensor([nfe]), levels=[visited])
