"""The RL arithmetic, as pure functions: GAE, reward scaling, DPPO's per-transition clip schedule,
the DPPO and adaptor PPO losses and the adaptor's reward (paper eq. 5). Tested against
hand-computed values in ``tests/test_rl.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from d3p_policy import DiffusionPolicy
from d3p_policy.diffusion import dppo_log_prob
from d3p_policy.sampling import transition_distribution

from .config import RLConfig


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    dones: np.ndarray,
    gamma: float,
    lam: float,
    terminals: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation along axis 0 (time); any trailing shape (e.g. envs).

    ``next_values[t]`` is V of the state after step t. ``dones[t]``: an episode ends after step t, so
    no advantage flows back across it. ``terminals[t]`` (default: ``dones``): that end is terminal,
    so V(next) is not bootstrapped; pass zeros to bootstrap through a time limit.
    Returns (advantages, returns = advantages + values).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    next_values = np.asarray(next_values, dtype=np.float64)
    cont = 1.0 - np.asarray(dones, dtype=np.float64)
    boot = cont if terminals is None else 1.0 - np.asarray(terminals, dtype=np.float64)
    adv = np.zeros_like(rewards)
    last = np.zeros_like(rewards[0]) if rewards.ndim > 1 else 0.0
    for t in range(rewards.shape[0] - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] * boot[t] - values[t]
        last = delta + gamma * lam * cont[t] * last
        adv[t] = last
    return adv, adv + values


def rollout_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    last_values: np.ndarray,
    dones: np.ndarray,
    gamma: float,
    lam: float,
    bootstrap_at_horizon: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE over a rollout's chunk steps (time first, then any env axes), as the trainer's update
    runs it. The value after step t is step t + 1's, except where an episode ended after step t
    (``dones``): there it is ``last_values[t]``, the critic's value of the observation the episode
    ended in, bootstrapped only if ``bootstrap_at_horizon`` (the end was the time limit, not a
    terminal state). Returns (advantages, returns)."""
    values = np.asarray(values, dtype=np.float64)
    next_values = np.where(dones, last_values, np.concatenate([values[1:], values[-1:]], axis=0))
    terminals = np.zeros_like(dones) if bootstrap_at_horizon else dones
    return gae(rewards, values, next_values, dones, gamma, lam, terminals)


class RunningRewardScaler:
    """Divides rewards by the running standard deviation of the discounted return (DPPO's
    ``reward_scale_running``), so the critic sees returns of order one whatever the task."""

    def __init__(self, num_envs: int, gamma: float, eps: float = 1e-8):
        self.gamma, self.eps = gamma, eps
        self.ret = np.zeros(num_envs)
        self.count, self.mean, self.var = 0.0, 0.0, 1.0

    def __call__(self, rewards: np.ndarray, firsts: np.ndarray) -> np.ndarray:
        """rewards, firsts: (T, E); ``firsts[t]`` marks the first step of an episode."""
        rets = np.zeros_like(rewards, dtype=np.float64)
        for t in range(rewards.shape[0]):
            self.ret = np.where(firsts[t], 0.0, self.ret) * self.gamma + rewards[t]
            rets[t] = self.ret
        self._update(rets.ravel())
        return rewards * self.scale

    @property
    def scale(self) -> float:
        """The factor rewards are multiplied by now (1 / the running std); reading it changes nothing."""
        return 1.0 / math.sqrt(self.var + self.eps)

    def _update(self, x: np.ndarray) -> None:
        n, m, v = float(x.size), float(x.mean()), float(x.var())
        total = self.count + n
        delta = m - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + v * n + delta**2 * self.count * n / total) / total
        self.count = total

    def state_dict(self) -> dict:
        return {"ret": self.ret.tolist(), "count": self.count, "mean": self.mean, "var": self.var}

    def load_state_dict(self, d: dict) -> None:
        self.ret = np.asarray(d["ret"], dtype=np.float64)
        self.count, self.mean, self.var = d["count"], d["mean"], d["var"]


def denoise_discount(chain_len: torch.Tensor, position: torch.Tensor, gamma_denoise: float) -> torch.Tensor:
    """γ_DENOISE^(steps left in the chain after this transition): 1 for the last transition."""
    return gamma_denoise ** (chain_len - position - 1).to(torch.float64)


def clip_coefficient(level_from: Any, num_levels: int, base: float, coef: float, rate: float) -> Any:
    """ε_clip of a transition leaving ``level_from`` (paper eq. 12, DPPO's schedule).

    Progress u = (N − i) / (N − 1) is 0 for the noisiest transition (i = N) and 1 for one leaving
    level 1, so ε grows from ``base`` to ``coef``: ε = base + (coef − base)(e^{rate·u} − 1)/(e^{rate} − 1).
    Works on floats and tensors.
    """
    u = (num_levels - level_from) / max(num_levels - 1, 1)
    if hasattr(u, "exp"):
        growth = (u * rate).exp() - 1
    else:
        growth = math.exp(rate * u) - 1
    return base + (coef - base) * growth / (math.exp(rate) - 1)


@dataclass
class PPOStats:
    pg_loss: float
    approx_kl: float
    clipfrac: float
    ratio: float


def clipped_pg_loss(
    logp_new: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: torch.Tensor | float
) -> tuple[torch.Tensor, PPOStats]:
    """PPO's clipped surrogate, −E[min(ρA, clip(ρ, 1 ± ε)A)], with a per-sample ε allowed."""
    logratio = logp_new - logp_old
    ratio = logratio.exp()
    clip_t = torch.as_tensor(clip, dtype=ratio.dtype)
    loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - clip_t, 1 + clip_t)).mean()
    with torch.no_grad():
        kl = ((ratio - 1) - logratio).mean().item()  # the k3 estimator
        clipfrac = ((ratio - 1).abs() > clip_t).float().mean().item()
    return loss, PPOStats(loss.item(), kl, clipfrac, ratio.mean().item())


def normalize(x: torch.Tensor) -> torch.Tensor:
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + 1e-8)


def dppo_policy_loss(
    logp_new: torch.Tensor,
    logp_old: torch.Tensor,
    env_adv: torch.Tensor,
    discount: torch.Tensor,
    clip: torch.Tensor,
) -> tuple[torch.Tensor, PPOStats]:
    """DPPO's loss over a minibatch of denoising transitions.

    ``env_adv``: the GAE advantage of each transition's environment step, normalised over the
    minibatch, then scaled by its denoising ``discount``; ``clip``: each transition's ε.
    """
    adv = normalize(env_adv) * discount.to(env_adv.dtype)
    return clipped_pg_loss(logp_new, logp_old, adv, clip)


def adaptor_reward(env_adv: np.ndarray, success: np.ndarray, nfe: np.ndarray, alpha: float, beta: float, gamma_s: float) -> np.ndarray:
    """r_K at the end of a chain (paper eq. 5): α·Â·γ_s^(sgn(Â)·stp) + β·r_s·γ_s^stp.

    A good action (Â > 0) earns less the more steps it took; a bad one (Â < 0) is penalised more
    the more steps it took; a successful episode's chains earn β·γ_s^stp.
    """
    env_adv = np.asarray(env_adv, dtype=np.float64)
    nfe = np.asarray(nfe, dtype=np.float64)
    return alpha * env_adv * gamma_s ** (np.sign(env_adv) * nfe) + beta * np.asarray(success, dtype=np.float64) * gamma_s**nfe


def transition_log_prob(
    policy: DiffusionPolicy,
    tables: tuple[torch.Tensor, torch.Tensor],
    obs: torch.Tensor,
    x_from: torch.Tensor,
    x_to: torch.Tensor,
    level_from: torch.Tensor,
    level_to: torch.Tensor,
    cfg: RLConfig,
) -> torch.Tensor:
    """log π_θ(x_to | x_from, o, i → j) per row, as recorded in rollouts and re-evaluated by DPPO."""
    mean, std = transition_distribution(policy.model, tables, obs, x_from, level_from, level_to, cfg.eta, cfg.std_min)
    return dppo_log_prob(x_to, mean, std, rows=policy.spec.act_steps, clamp=cfg.logprob_clamp)
