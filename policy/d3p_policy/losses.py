"""The behaviour-cloning objective: DDPM noise prediction with t uniform over the T timesteps."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .networks import DiffusionMLP


def q_sample(x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, alpha_bars: torch.Tensor) -> torch.Tensor:
    """Forward diffusion: √ᾱ_t x0 + √(1 − ᾱ_t) ε. x0, noise: (B, Tp, Da); t: (B,) int64."""
    ab = alpha_bars.to(x0.device)[t].reshape(-1, *([1] * (x0.dim() - 1)))
    return ab.sqrt() * x0 + (1 - ab).sqrt() * noise


def ddpm_loss(
    model: DiffusionMLP,
    x0: torch.Tensor,
    obs: torch.Tensor,
    alpha_bars: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """MSE(ε̂, ε) for normalised chunks x0 (B, Tp, Da) given normalised obs (B, obs_dim)."""
    b = x0.shape[0]
    t = torch.randint(0, alpha_bars.shape[0], (b,), generator=generator).to(x0.device)
    noise = torch.randn(x0.shape, generator=generator).to(x0.device)
    return F.mse_loss(model(q_sample(x0, t, noise, alpha_bars), t, obs), noise)
