"""Samplers built on the one per-row denoising step.

A sampler is a denoising chain plus a *stride rule* that says, for each row, which level comes
next. ``FixedSteps`` walks the K-step DDIM grid; ``AdaptorStrides`` asks the adaptor. Both drive
``sample_chain``, so fixed-K and D3P sampling differ only in that rule — exactly as in the server's
batched engine, which runs the same functions one step at a time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch

from .diffusion import ddim_step, ddim_transition
from .networks import Adaptor, DiffusionMLP, next_level
from .schedule import NoiseSchedule


class StrideRule(Protocol):
    def __call__(self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """Next level (B,) int64 for rows at ``level`` (B,) with chunks x (B, Tp, Da)."""
        ...


class FixedSteps:
    """The fixed K-step sampler: rows move along round(linspace(N, 0, K + 1)).

    A row pushed off the grid (by an NFE bound) continues at the next grid level below it.
    """

    def __init__(self, schedule: NoiseSchedule, steps: int):
        self.steps = steps
        grid = schedule.fixed_levels(steps)
        table = torch.zeros(schedule.num_levels + 1, dtype=torch.int64)
        for level in range(1, schedule.num_levels + 1):
            table[level] = max(g for g in grid if g < level)
        self._next = table

    def __call__(self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        return self._next.to(level.device)[level]


class AdaptorStrides:
    """D3P's rule: the adaptor picks the stride; deterministic (k = mean) unless told to sample."""

    def __init__(self, adaptor: Adaptor, deterministic: bool = True, generator: torch.Generator | None = None):
        self.adaptor = adaptor
        self.deterministic = deterministic
        self.generator = generator

    def __call__(self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        if self.deterministic:
            k, _ = self.adaptor(obs, x, level)
        else:
            k, _ = self.adaptor.sample_stride(obs, x, level, self.generator)
        return next_level(level, k)


def bound_next_level(
    level: torch.Tensor,
    proposed: torch.Tensor,
    nfe_done: torch.Tensor,
    min_nfe: torch.Tensor,
    max_nfe: torch.Tensor,
) -> torch.Tensor:
    """Apply per-row NFE bounds to the next levels a stride rule proposed. All (B,) int64.

    ``nfe_done`` counts evaluations before this step; a bound of 0 means none. ``max_nfe`` wins
    over ``min_nfe``: once a row's budget is spent it jumps to level 0. ``min_nfe`` keeps a row high
    enough that it can still take the steps it owes (each step descends at least one level).
    """
    after = nfe_done + 1
    owed = torch.clamp(min_nfe - after, min=0)  # steps still owed after this one
    nxt = torch.where(min_nfe > 0, torch.maximum(proposed, torch.minimum(owed, level - 1)), proposed)
    return torch.where((max_nfe > 0) & (after >= max_nfe), torch.zeros_like(nxt), nxt)


@dataclass
class ChainResult:
    """What a batch of denoising chains produced."""

    actions: torch.Tensor  # (B, Tp, Da) normalised clean chunks, in [-1, 1]
    nfe: torch.Tensor  # (B,) base-network evaluations per row
    levels: list[list[int]] = field(default_factory=list)  # levels each row visited, top to 0


def denoise_once(
    model: DiffusionMLP,
    schedule_tables: tuple[torch.Tensor, torch.Tensor],
    obs: torch.Tensor,
    x: torch.Tensor,
    level: torch.Tensor,
    level_to: torch.Tensor,
    eta: float = 0.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """One base-network evaluation and one DDIM step for rows at mixed levels. Returns x_j."""
    level_t, level_ab = schedule_tables
    eps = model(x, level_t.to(level.device)[level], obs, level_to)
    return ddim_step(x, eps, level, level_to, level_ab, eta=eta, generator=generator).x_next


def initial_noise(batch: int, horizon_steps: int, action_dim: int, generator: torch.Generator | None) -> torch.Tensor:
    """X^N ~ N(0, I), drawn on the CPU so a seed gives the same chunk on every device. (B, Tp, Da)."""
    return torch.randn((batch, horizon_steps, action_dim), generator=generator)


class ChainStep(Protocol):
    def __call__(
        self, rows: torch.Tensor, x: torch.Tensor, level: torch.Tensor, nfe_done: torch.Tensor, /
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """For the still-denoising ``rows`` (A,) of the batch, at ``level`` (A,) with chunks x
        (A, Tp, Da) after ``nfe_done`` (A,) evaluations: (x at the next level, the next level)."""
        ...


def run_chain(x: torch.Tensor, num_levels: int, step: ChainStep, record_levels: bool = True) -> ChainResult:
    """The denoising loop every sampler shares: each row starts at the top level with its chunk in
    ``x`` (B, Tp, Da) and takes ``step``s until it reaches level 0; rows that are done drop out of
    later steps. Inference (``sample_chain``) and RL rollouts (which also record every transition)
    differ only in their ``step``."""
    b = x.shape[0]
    level = torch.full((b,), num_levels, dtype=torch.int64, device=x.device)
    nfe = torch.zeros(b, dtype=torch.int64)
    visited = [[num_levels] for _ in range(b)] if record_levels else []
    while True:
        active = torch.nonzero(level > 0).squeeze(-1)
        if active.numel() == 0:
            break
        x_next, nxt = step(active, x[active], level[active], nfe[active.cpu()])
        x[active] = x_next
        level[active] = nxt
        nfe[active.cpu()] += 1
        if record_levels:
            for r, j in zip(active.tolist(), nxt.tolist()):
                visited[r].append(j)
    return ChainResult(actions=x, nfe=nfe, levels=visited)


@torch.inference_mode()
def sample_chain(
    model: DiffusionMLP,
    schedule: NoiseSchedule,
    obs: torch.Tensor,
    rule: StrideRule,
    eta: float = 0.0,
    generator: torch.Generator | None = None,
    x_init: torch.Tensor | None = None,
    min_nfe: int = 0,
    max_nfe: int = 0,
) -> ChainResult:
    """Denoise a batch from the top level to level 0, each row on its own path.

    obs: (B, obs_dim) normalised. ``min_nfe`` / ``max_nfe`` (0 = none) bound every row's chain as
    ``bound_next_level`` does.
    """
    cfg = model.config
    device = obs.device
    x = (x_init if x_init is not None else initial_noise(obs.shape[0], cfg.horizon_steps, cfg.action_dim, generator)).to(device)
    tables = (schedule.level_timesteps(), schedule.level_alpha_bars())

    def step(rows: torch.Tensor, xa: torch.Tensor, la: torch.Tensor, done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        oa = obs[rows]
        nxt = rule(oa, xa, la)
        if min_nfe or max_nfe:
            nxt = bound_next_level(la, nxt, done.to(device), torch.full_like(la, min_nfe), torch.full_like(la, max_nfe))
        return denoise_once(model, tables, oa, xa, la, nxt, eta, generator), nxt

    return run_chain(x, schedule.num_levels, step)


def transition_distribution(
    model: DiffusionMLP,
    schedule_tables: tuple[torch.Tensor, torch.Tensor],
    obs: torch.Tensor,
    x: torch.Tensor,
    level: torch.Tensor,
    level_to: torch.Tensor,
    eta: float,
    std_min: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (B, Tp, Da) and std (B,) of the Gaussian transition x_i → x_j for rows at mixed levels:
    what RL rollouts sample from and what the policy update re-evaluates (with gradients)."""
    level_t, level_ab = schedule_tables
    ab = level_ab.to(x.device)
    eps = model(x, level_t.to(level.device)[level], obs, level_to)
    eta_t = torch.full((x.shape[0],), float(eta), dtype=x.dtype, device=x.device)
    mean, std, _ = ddim_transition(x, eps, ab[level], ab[level_to], eta_t, std_min)
    return mean, std
