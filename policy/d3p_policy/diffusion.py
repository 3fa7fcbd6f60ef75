"""The denoising step as a pure function over a batch whose rows sit at different levels.

No scheduler object holds state here: every row carries its own current level i, next level j and
η, because the server batches rows at different levels and RL rollouts need each transition's
Gaussian likelihood. All tensors are (B, Tp, Da) for chunks and (B,) for per-row quantities.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# DPPO's settings for RL rollouts: a floor on the sampling std and a clamp on the noise.
RL_STD_MIN = 0.1
NOISE_CLAMP = 3.0


@dataclass
class StepResult:
    """One denoising transition for every row of a batch."""

    x_next: torch.Tensor  # (B, Tp, Da) the chunk at level j
    mean: torch.Tensor  # (B, Tp, Da) mean of the Gaussian transition
    std: torch.Tensor  # (B,) std actually used to sample (after the floor)
    x0_pred: torch.Tensor  # (B, Tp, Da) the clipped clean-action prediction


def _rows(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Broadcast a per-row (B,) tensor against (B, ...)."""
    return v.reshape(v.shape[0], *([1] * (like.dim() - 1)))


def ddim_transition(
    x: torch.Tensor,
    eps: torch.Tensor,
    alpha_i: torch.Tensor,
    alpha_j: torch.Tensor,
    eta: torch.Tensor,
    std_min: torch.Tensor | float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean and std of the DDIM transition x_i → x_j (DESIGN §2), per row.

    x, eps: (B, Tp, Da); alpha_i, alpha_j, eta: (B,) with ᾱ_j > ᾱ_i. ``std_min`` floors the sampling
    std (0.1 in RL rollouts); the mean uses the un-floored σ, as in DPPO.
    Returns (mean (B, Tp, Da), std (B,), x0_pred (B, Tp, Da)).
    """
    a_i, a_j = _rows(alpha_i, x), _rows(alpha_j, x)
    x0 = ((x - (1 - a_i).sqrt() * eps) / a_i.sqrt()).clamp(-1.0, 1.0)
    eps_tilde = (x - a_i.sqrt() * x0) / (1 - a_i).sqrt()
    sigma = eta * ((1 - alpha_j) / (1 - alpha_i)).sqrt() * (1 - alpha_i / alpha_j).clamp(min=0).sqrt()
    s = _rows(sigma, x)
    mean = a_j.sqrt() * x0 + (1 - a_j - s**2).clamp(min=0).sqrt() * eps_tilde
    std = torch.maximum(sigma, torch.as_tensor(std_min, dtype=sigma.dtype, device=sigma.device).expand_as(sigma))
    # A row with η = 0 is deterministic whatever the floor.
    std = torch.where(eta > 0, std, torch.zeros_like(std))
    return mean, std, x0


def ddim_step(
    x: torch.Tensor,
    eps: torch.Tensor,
    level_from: torch.Tensor,
    level_to: torch.Tensor,
    level_alpha_bars: torch.Tensor,
    eta: torch.Tensor | float = 0.0,
    std_min: float = 0.0,
    generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
) -> StepResult:
    """Move every row from its level i to its level j < i with one DDIM step.

    x, eps: (B, Tp, Da); level_from, level_to: (B,) int64; level_alpha_bars: (N + 1,) from
    ``NoiseSchedule.level_alpha_bars``; eta: scalar or (B,). Noise is standard normal clamped to ±3
    (DPPO), drawn from ``generator`` unless given.
    """
    if torch.any((level_to >= level_from) | (level_to < 0)):  # one check on the hot path; the message says which
        if torch.any(level_to >= level_from):
            raise ValueError("every row must move to a lower level (level_to < level_from)")
        raise ValueError("levels must be >= 0")
    ab = level_alpha_bars.to(x.device)
    eta_t = torch.as_tensor(eta, dtype=x.dtype, device=x.device).expand(x.shape[0])
    mean, std, x0 = ddim_transition(x, eps, ab[level_from], ab[level_to], eta_t, std_min)
    deterministic = isinstance(eta, float | int) and eta == 0  # std is 0 for every row: no need to look
    if not deterministic and torch.any(std > 0):
        if noise is None:
            noise = torch.randn(x.shape, generator=generator, dtype=x.dtype, device="cpu").to(x.device)
        x_next = mean + _rows(std, x) * noise.clamp(-NOISE_CLAMP, NOISE_CLAMP)
    else:
        x_next = mean
    return StepResult(x_next=x_next, mean=mean, std=std, x0_pred=x0)


def gaussian_log_prob(x_next: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Log-likelihood of each row's transition under N(mean, std² I), summed over the chunk.

    x_next, mean: (B, Tp, Da); std: (B,) > 0. Returns (B,).
    """
    dist = torch.distributions.Normal(mean, _rows(std, mean).expand_as(mean))
    return dist.log_prob(x_next).flatten(1).sum(dim=1)


def dppo_log_prob(
    x_next: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    rows: int | None = None,
    clamp: tuple[float, float] | None = (-5.0, 2.0),
) -> torch.Tensor:
    """DPPO's likelihood of a transition: the per-element Gaussian log density, clamped per element,
    averaged over the first ``rows`` rows of the chunk (the executed actions). (B,)

    Averaging instead of summing keeps PPO ratios of a 28-dimensional chunk in the range the clip
    coefficients 0.001–0.01 were tuned for; the clamp bounds the contribution of one outlier.
    """
    if rows is not None:
        x_next, mean = x_next[:, :rows], mean[:, :rows]
    lp = torch.distributions.Normal(mean, _rows(std, mean).expand_as(mean)).log_prob(x_next)
    if clamp is not None:
        lp = lp.clamp(min=clamp[0], max=clamp[1])
    return lp.flatten(1).mean(dim=1)
