"""Consistency-policy distillation (Prasad et al., 2024), on this project's noise levels.

The student g_θ(o, X^i, i, s) maps a chunk at level i to level s < i in one evaluation. It is the
base network with one more input, an embedding of the target level s (``DiffusionMLP`` with
``NetworkConfig.consistency``), and it keeps the teacher's output: a noise prediction ε̂, turned
into the jump by the deterministic DDIM transition i → s (``jump``). The s embedding enters switched
off, so the student starts as the teacher's DDIM step from any level to any lower one, and
distillation only has to make those long jumps land where the teacher's chain of short steps lands.

Since a jump is the DDIM transition with the student's ε̂, sampling K jumps along the fixed K-step
grid is exactly what ``FixedSteps`` and ``denoise_once`` compute when the network reads the target
level: a student checkpoint is served and evaluated by the same batched code as any other policy,
under the sampler name ``cp:K``.

Losses (the paper's eq. for CP, both under the pseudo-Huber distance d):

- DSM: d(x0, g(o, x_i, i, 0)) with x_i the data chunk x0 noised to level i;
- CTM: d(g(o, g(o, x_i, i, s), s, 0), sg[g(o, g(o, x_{i−1}, i−1, s), s, 0)]) where x_{i−1} is the
  teacher's one-level DDIM step from x_i and sg a stop-gradient copy of the student.

Levels follow ``NoiseSchedule``: level ℓ ≥ 1 is DDPM timestep τ(ℓ), level 0 is the clean chunk.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from .diffusion import ddim_transition
from .losses import q_sample
from .networks import DiffusionMLP


def pseudo_huber(x: torch.Tensor, y: torch.Tensor, c: float) -> torch.Tensor:
    """d(x, y) = √(‖x − y‖² + c²) − c per row (the norm over every dimension but the first)."""
    return ((x - y).flatten(1).pow(2).sum(dim=1) + c * c).sqrt() - c


def default_huber_c(dim: int) -> float:
    """The pseudo-Huber constant of improved consistency training: 0.00054 · √dim."""
    return 0.00054 * math.sqrt(dim)


def student_from_teacher(teacher: DiffusionMLP) -> DiffusionMLP:
    """g_θ: the teacher's network and weights, plus the target-level input (switched off), so the
    student starts as the teacher's DDIM jump from any level to any lower one."""
    student = DiffusionMLP(replace(teacher.config, consistency=True))
    missing, unexpected = student.load_state_dict(teacher.state_dict(), strict=False)
    if unexpected or any(not k.startswith(("target_mlp.", "target_in.")) for k in missing):
        raise ValueError(f"the teacher's weights do not fit its config: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return student


@dataclass(frozen=True)
class Levels:
    """What the jumps need of a ``NoiseSchedule``: ᾱ and the DDPM timestep of every level."""

    alpha_bars: torch.Tensor  # (N + 1,), ᾱ = 1 at level 0
    timesteps: torch.Tensor  # (N + 1,) int64

    @classmethod
    def of(cls, schedule) -> Levels:
        return cls(schedule.level_alpha_bars(), schedule.level_timesteps())


def jump(
    model: DiffusionMLP, levels: Levels, obs: torch.Tensor, x: torch.Tensor, i: torch.Tensor, s: torch.Tensor, clip: bool = True
) -> torch.Tensor:
    """g(o, x, i, s): every row from its level i to its level s ≤ i in one evaluation (s = i: x itself).

    ``clip`` clamps the clean-chunk estimate to the action range [-1, 1], as every sampler here does;
    the losses jump without it, since a clamped estimate has no gradient where it is clamped.
    """
    ab = levels.alpha_bars.to(x.device)
    same = s == i
    # A row that stays where it is gets a stand-in jump 1 → 0 (finite, then discarded): at level 0 the
    # DDIM transition divides by 1 − ᾱ = 0, and a NaN there would reach the gradients through where.
    i_, s_ = torch.where(same, torch.ones_like(i), i), torch.where(same, torch.zeros_like(s), s)
    eps = model(x, levels.timesteps.to(x.device)[i_], obs, s_)
    if clip:
        out, _, _ = ddim_transition(x, eps, ab[i_], ab[s_], torch.zeros_like(ab[i_]))
    else:  # the same deterministic DDIM jump, unclamped
        a_i, a_s = (v.reshape(-1, *([1] * (x.dim() - 1))) for v in (ab[i_], ab[s_]))
        x0 = (x - (1 - a_i).sqrt() * eps) / a_i.sqrt()
        out = a_s.sqrt() * x0 + (1 - a_s).sqrt() * eps
    return torch.where(same.reshape(-1, *([1] * (x.dim() - 1))), x, out)


def teacher_step(teacher: DiffusionMLP, levels: Levels, obs: torch.Tensor, x: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
    """The teacher's deterministic DDIM step from level i to i − 1."""
    ab = levels.alpha_bars.to(x.device)
    with torch.no_grad():
        eps = teacher(x, levels.timesteps.to(x.device)[i], obs)
        mean, _, _ = ddim_transition(x, eps, ab[i], ab[i - 1], torch.zeros_like(ab[i]))
    return mean


def dsm_loss(
    model: DiffusionMLP, levels: Levels, obs: torch.Tensor, x0: torch.Tensor, i: torch.Tensor, noise: torch.Tensor, c: float
) -> torch.Tensor:
    """Mean over rows of d(x0, g(o, x_i, i, 0)); i (B,) in 1..N."""
    x_i = q_sample(x0, i, noise, levels.alpha_bars)  # x0 diffused to level i
    return pseudo_huber(jump(model, levels, obs, x_i, i, torch.zeros_like(i), clip=False), x0, c).mean()


def ctm_loss(
    model: DiffusionMLP,
    target: DiffusionMLP,
    teacher: DiffusionMLP,
    levels: Levels,
    obs: torch.Tensor,
    x0: torch.Tensor,
    i: torch.Tensor,
    s: torch.Tensor,
    noise: torch.Tensor,
    c: float,
) -> torch.Tensor:
    """Mean over rows of d(g(g(x_i, i, s), s, 0), sg[g⁻(g⁻(x_{i−1}, i−1, s), s, 0)]); i in 1..N, s ≤ i − 1.

    ``target`` is the stop-gradient student g⁻ (a copy of ``model``, or its moving average).
    """
    zero = torch.zeros_like(i)
    x_i = q_sample(x0, i, noise, levels.alpha_bars)  # x0 diffused to level i
    x_prev = teacher_step(teacher, levels, obs, x_i, i)
    pred = jump(model, levels, obs, jump(model, levels, obs, x_i, i, s, clip=False), s, zero, clip=False)
    with torch.no_grad():
        want = jump(target, levels, obs, jump(target, levels, obs, x_prev, i - 1, s, clip=False), s, zero, clip=False)
    return pseudo_huber(pred, want, c).mean()


def frozen_copy(model: DiffusionMLP) -> DiffusionMLP:
    """A copy of ``model`` with no gradients: the target network g⁻."""
    target = copy.deepcopy(model)
    target.requires_grad_(False)
    return target


def sample_levels(num_levels: int, batch: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(i, s) per row for the CTM loss: i uniform in 1..N, s uniform in 0..i − 1."""
    i = torch.randint(1, num_levels + 1, (batch,), generator=generator)
    s = (torch.rand(batch, generator=generator) * i).long()  # 0..i-1
    return i, s


def cp_levels(num_levels: int, steps: int) -> list[int]:
    """The levels a ``steps``-step consistency sample visits: the fixed K-step grid
    (``NoiseSchedule.fixed_levels``), so a student that is still the teacher samples as fixed K does."""
    if not 1 <= steps <= num_levels:
        raise ValueError(f"steps must be in 1..{num_levels}, got {steps}")
    return [int(v) for v in np.round(np.linspace(num_levels, 0, steps + 1))]


def cp_sample(model: DiffusionMLP, levels: Levels, obs: torch.Tensor, x_top: torch.Tensor, steps: int) -> torch.Tensor:
    """A chunk in ``steps`` jumps from pure noise ``x_top`` at the top level (NFE = steps)."""
    path = cp_levels(levels.alpha_bars.shape[0] - 1, steps)
    x = x_top
    b = x.shape[0]
    for a, z in zip(path[:-1], path[1:], strict=True):
        i = torch.full((b,), a, dtype=torch.int64, device=x.device)
        x = jump(model, levels, obs, x, i, torch.full_like(i, z))
    return x
