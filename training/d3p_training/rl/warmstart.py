"""Warm-starting the adaptor from how much each state's action depends on K (ours, not the paper's).

The controlled task showed that where the adaptor starts decides what it can learn: from a stride
that no rollout ever varies far enough, no outcome depends on where the steps go, and eq. 5's step
discount only lowers the NFE everywhere at once (docs/training.md, "An adaptor that allocates").
The paper starts every state at one stride. This starts each state near the steps it needs, read off
the base policy without an environment step:

1. **Gaps.** For each observation and a few initial noises, the K-step DDIM chunk (η = 0) is
   compared with the N-step one from the same noise, for K = 1..N: the RMS difference of the Ta
   executed actions in the normalised action space, averaged over the noises. Where the few-step
   sample lands far from the full chain (a sharp or multimodal action distribution), the gap is large.
2. **Steps needed.** A state needs the fewest K whose gap is at most τ. τ is not a knob: it is set so
   that the mean over the observations is the budget B (``--adaptor-warm-start-nfe``), so the warm
   start spends the NFE the paper's constant initialisation would, only placed where it matters.
3. **Fit.** The adaptor's mean is regressed (MSE) onto the strides of each state's K-step grid,
   i − j + ½ at every transition i → j of that chain (so ⌊k⌋ is the grid's step), on the chain
   states the fixed sampler visits. Its log-std stays at its initial value: PPO still explores.

The observations are those of the last stage-1 rollout, so the warm start costs no env step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from d3p_policy import DiffusionPolicy
from d3p_policy.sampling import AdaptorStrides, FixedSteps, denoise_once, initial_noise, sample_chain


@dataclass
class WarmStart:
    """What the warm start did, kept in the run's stage state and ``warm_start.json``."""

    observations: int
    draws: int
    budget: float
    tau: float  # the gap threshold that makes the mean steps needed the budget
    steps_mean: float  # mean steps needed over the observations (≤ budget)
    steps_histogram: list[int]  # observations needing K = 1..N
    gap_mean: list[float]  # mean gap at K = 1..N
    fit_loss: float  # final MSE of the fitted mean stride
    nfe_fit: float  # mean NFE of the fitted adaptor (k = mean, η = 0) on the observations, before the shift
    fit_agreement: float  # share of those chains that take exactly the steps their state needs
    bias_shift: float  # the constant added to the mean stride to bring the NFE back to the budget
    nfe_after: float  # mean NFE after the shift (≤ budget, or the nearest above it a shift reaches)

    def to_dict(self) -> dict:
        return asdict(self)


@torch.no_grad()
def action_gaps(policy: DiffusionPolicy, obs: torch.Tensor, draws: int, generator: torch.Generator) -> torch.Tensor:
    """(M, N): for each normalised observation and K = 1..N, the RMS distance between the executed
    actions of the K-step and the N-step DDIM chunk from the same initial noise, averaged over
    ``draws`` noises."""
    model, schedule = policy.model, policy.schedule
    n, ta = schedule.num_levels, policy.spec.act_steps
    c = model.config
    m = obs.shape[0]
    total = torch.zeros(m, n)
    rep = obs.repeat(draws, 1)
    x0 = initial_noise(rep.shape[0], c.horizon_steps, c.action_dim, generator)
    chunks = [sample_chain(model, schedule, rep, FixedSteps(schedule, k), x_init=x0.clone()).actions[:, :ta] for k in range(1, n + 1)]
    ref = chunks[-1]
    for k, a in enumerate(chunks):
        rms = ((a - ref) ** 2).mean(dim=(1, 2)).sqrt()
        total[:, k] = rms.reshape(draws, m).mean(0)
    return total


def steps_needed(gaps: torch.Tensor, budget: float) -> tuple[torch.Tensor, float]:
    """The fewest K (1..N) with gap ≤ τ for each row, with τ the smallest threshold whose mean steps
    is at most ``budget``. → (steps (M,) int64, τ)."""
    n = gaps.shape[1]
    if not 1.0 <= budget <= n:
        raise ValueError(f"the warm start's NFE budget must be in [1, {n}], got {budget}")

    def steps(tau: float) -> torch.Tensor:
        ok = gaps <= tau
        ok[:, -1] = True  # the N-step chunk is its own reference
        return ok.float().argmax(dim=1) + 1

    # Mean steps falls as τ grows; the candidates are the gaps themselves (and 0: every state at N).
    candidates = np.unique(np.concatenate([[0.0], gaps.numpy().ravel()]))
    lo, hi = 0, len(candidates) - 1  # steps(candidates[hi]) is 1 everywhere: within any budget ≥ 1
    while lo < hi:
        mid = (lo + hi) // 2
        if float(steps(float(candidates[mid])).float().mean()) <= budget:
            hi = mid
        else:
            lo = mid + 1
    tau = float(candidates[lo])
    return steps(tau), tau


def grid_transitions(
    policy: DiffusionPolicy, obs: torch.Tensor, steps: torch.Tensor, draws: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The chain states each observation's own K-step grid visits (η = 0, ``draws`` noises each) and
    the stride that takes each one to the grid's next level: (obs, x, level, target stride)."""
    model, schedule = policy.model, policy.schedule
    tables = (schedule.level_timesteps(), schedule.level_alpha_bars())
    c = model.config
    rows: list[tuple[torch.Tensor, ...]] = []
    with torch.no_grad():
        for k in torch.unique(steps).tolist():
            o = obs[steps == k].repeat(draws, 1)
            x = initial_noise(o.shape[0], c.horizon_steps, c.action_dim, generator)
            grid = schedule.fixed_levels(int(k))
            for i, j in zip(grid[:-1], grid[1:]):
                level = torch.full((o.shape[0],), i, dtype=torch.int64)
                rows.append((o, x.clone(), level, torch.full((o.shape[0],), i - j + 0.5)))
                x = denoise_once(model, tables, o, x, level, torch.full_like(level, j))
    o, x, level, target = (torch.cat(parts) for parts in zip(*rows))
    return o, x, level, target


def warm_start_adaptor(
    policy: DiffusionPolicy,
    obs: torch.Tensor,
    budget: float,
    max_observations: int,
    draws: int,
    seed: int,
    epochs: int = 300,
    lr: float = 1e-3,
) -> WarmStart:
    """Fit ``policy.adaptor``'s mean to the steps each of (up to ``max_observations`` of) the
    normalised observations ``obs`` (M, obs_dim) needs within ``budget`` mean NFE. In place."""
    adaptor = policy.adaptor
    if adaptor is None:
        raise ValueError("the warm start needs a policy with an adaptor (mode d3p)")
    gen = torch.Generator().manual_seed(seed)
    if obs.shape[0] > max_observations:
        obs = obs[torch.randperm(obs.shape[0], generator=gen)[:max_observations]]
    gaps = action_gaps(policy, obs, draws, gen)
    steps, tau = steps_needed(gaps, budget)
    o, x, level, target = grid_transitions(policy, obs, steps, draws, gen)
    params = [p for name, p in adaptor.named_parameters() if name != "log_std"]
    opt = torch.optim.Adam(params, lr=lr)
    batch = 4096
    loss = torch.tensor(0.0)
    bias_fit = 0.0
    for _ in range(epochs):
        for idx in torch.randperm(o.shape[0], generator=gen).split(batch):
            mean, _ = adaptor(o[idx], x[idx], level[idx])
            loss = ((mean - target[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    bias_fit = adaptor.head.bias.detach().item()
    nfe_fit, nfe = calibrate_budget(policy, obs, budget, draws, gen)
    n = policy.schedule.num_levels
    return WarmStart(
        observations=int(obs.shape[0]),
        draws=draws,
        budget=budget,
        tau=round(tau, 5),
        steps_mean=round(float(steps.float().mean()), 3),
        steps_histogram=torch.bincount(steps, minlength=n + 1)[1:].tolist(),
        gap_mean=[round(float(g), 4) for g in gaps.mean(0)],
        fit_loss=round(float(loss.detach()), 4),
        nfe_fit=round(float(nfe_fit.float().mean()), 3),
        fit_agreement=round(float((nfe_fit == steps.repeat(draws)).float().mean()), 3),
        bias_shift=round(adaptor.head.bias.detach().item() - bias_fit, 3),
        nfe_after=round(float(nfe.float().mean()), 3),
    )


@torch.no_grad()
def calibrate_budget(
    policy: DiffusionPolicy, obs: torch.Tensor, budget: float, draws: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Shift the adaptor's mean stride by one constant so its chains (k = mean, η = 0) on ``obs``
    spend at most ``budget`` NFE on average, as close to it as a shift gets. Regressing strides
    averages them where the steps a state needs vary between near neighbours, and a mean stride
    between two grids' takes the shorter stride's steps, so the fit alone spends more than the
    budget. → (NFE per chain before the shift, after it)."""
    adaptor = policy.adaptor
    assert adaptor is not None
    c = policy.model.config
    rep = obs.repeat(draws, 1)
    x0 = initial_noise(rep.shape[0], c.horizon_steps, c.action_dim, generator)
    bias0 = adaptor.head.bias.detach().item()

    def nfe(shift: float) -> torch.Tensor:
        adaptor.head.bias.fill_(bias0 + shift)
        return sample_chain(policy.model, policy.schedule, rep, AdaptorStrides(adaptor), x_init=x0.clone()).nfe

    before = nfe(0.0)
    lo, hi = -float(policy.schedule.num_levels), float(policy.schedule.num_levels)  # NFE falls as the shift grows
    if float(before.float().mean()) <= budget:
        hi = 0.0
    for _ in range(30):
        mid = (lo + hi) / 2
        if float(nfe(mid).float().mean()) <= budget:
            hi = mid
        else:
            lo = mid
    return before, nfe(hi)
