"""Noise schedule and noise levels (DESIGN §2).

Training uses T = 100 DDPM timesteps with a cosine ᾱ schedule. Sampling works on N = 10 *levels*:
level ℓ ≥ 1 is DDPM timestep τ(ℓ) = (ℓ − 1)·T/N (DPPO's DDIM grid: the top level is t = 90, level 1
is t = 0) and level 0 is the clean action with ᾱ = 1. Every sampler — fixed K steps, the adaptor, the
server's batched engine — moves rows between these levels.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch


def cosine_alpha_bars(num_timesteps: int, s: float = 0.008) -> np.ndarray:
    """ᾱ_t for t = 0..T-1 of the cosine schedule (Nichol & Dhariwal), betas clipped at 0.999.

    Returns (T,) float64, decreasing from ~1 to ~0.
    """
    steps = num_timesteps + 1
    x = np.linspace(0, steps, steps)
    f = np.cos(((x / steps) + s) / (1 + s) * math.pi * 0.5) ** 2
    f = f / f[0]
    betas = np.clip(1 - (f[1:] / f[:-1]), 0, 0.999)
    return np.cumprod(1.0 - betas)


@dataclass(frozen=True)
class NoiseSchedule:
    """The DDPM schedule plus the N sampling levels. Stored in every checkpoint manifest."""

    num_timesteps: int = 100  # T, DDPM timesteps used in training
    num_levels: int = 10  # N, the paper's "max denoise steps"
    kind: str = "cosine"

    def __post_init__(self) -> None:
        if self.kind != "cosine":
            raise ValueError(f"unsupported noise schedule kind {self.kind!r}; only 'cosine'")
        if self.num_levels < 1 or self.num_timesteps % self.num_levels != 0:
            raise ValueError(f"num_timesteps ({self.num_timesteps}) must be a positive multiple of num_levels ({self.num_levels})")

    def to_dict(self) -> dict:
        return asdict(self)

    def alpha_bars(self) -> torch.Tensor:
        """ᾱ_t for each DDPM timestep. Returns (T,) float32."""
        return torch.tensor(cosine_alpha_bars(self.num_timesteps), dtype=torch.float32)

    def level_timesteps(self) -> torch.Tensor:
        """DDPM timestep of each level; level 0 (clean) maps to 0 but is never fed to the network.

        Returns (N + 1,) int64.
        """
        stride = self.num_timesteps // self.num_levels
        t = torch.arange(self.num_levels + 1, dtype=torch.int64) * stride - stride
        return t.clamp(min=0)

    def level_alpha_bars(self) -> torch.Tensor:
        """ᾱ of each level, with ᾱ = 1 at level 0. Returns (N + 1,) float32."""
        ab = self.alpha_bars()[self.level_timesteps()]
        ab[0] = 1.0
        return ab

    def fixed_levels(self, steps: int) -> list[int]:
        """The levels a fixed K-step sampler visits: round(linspace(N, 0, K + 1)), top to clean."""
        if not 1 <= steps <= self.num_levels:
            raise ValueError(f"steps must be in 1..{self.num_levels}, got {steps}")
        return [int(v) for v in np.round(np.linspace(self.num_levels, 0, steps + 1))]
