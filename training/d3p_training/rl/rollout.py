"""Rollouts of the two-layer MDP: every denoising step is a transition, the environment moves only
when a chain reaches level 0 (paper eq. 3).

For each environment step, a chain per env runs from level N to 0 with η = 1 (a Gaussian per
transition, std floored at 0.1) and the stride of each step comes either from the fixed K-step grid
or, in D3P mode, from a stride sampled from the adaptor. Every transition records what the two PPO
updates need: chain state, levels, the base log-likelihood, and in D3P mode the stride, its
log-likelihood and the adaptor critic's value.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from d3p_policy import DiffusionPolicy, FixedSteps
from d3p_policy.diffusion import NOISE_CLAMP, dppo_log_prob
from d3p_policy.networks import next_level
from d3p_policy.sampling import initial_noise, run_chain, transition_distribution

from .config import RLConfig
from .critics import AdaptorCritic
from .ppo import transition_log_prob
from .vecenv import VecEnv


@dataclass
class Transitions:
    """Denoising transitions of one iteration, flat over (env step, env, position in chain). M rows."""

    step: torch.Tensor  # (M,) env-step index s within the iteration
    env: torch.Tensor  # (M,) env index e
    pos: torch.Tensor  # (M,) position in the chain, 0 = the noisiest
    length: torch.Tensor  # (M,) the chain's NFE
    x_from: torch.Tensor  # (M, Tp, Da) chunk at level_from
    x_to: torch.Tensor  # (M, Tp, Da) the sampled chunk at level_to
    level_from: torch.Tensor  # (M,) int64
    level_to: torch.Tensor  # (M,) int64
    logp: torch.Tensor  # (M,) base log-likelihood (DPPO's clamped mean per element)
    stride: torch.Tensor  # (M,) sampled stride k (D3P mode; 0 otherwise)
    logp_stride: torch.Tensor  # (M,) its log-likelihood under the adaptor
    value_stride: torch.Tensor  # (M,) the adaptor critic's V_K(o, X^i, i)

    def __len__(self) -> int:
        return int(self.step.shape[0])


@dataclass
class Rollout:
    """One iteration: ``episodes_per_iteration`` synchronized episodes in each of E envs, S chunk steps."""

    obs: torch.Tensor  # (S, E, obs_dim) normalised o_t
    next_obs: torch.Tensor  # (S, E, obs_dim) normalised o_{t+1} (the last observation at an episode's end)
    rewards: np.ndarray  # (S, E) summed over the chunk's Ta env steps
    success: np.ndarray  # (S, E) the task was in success during the chunk
    dones: np.ndarray  # (S, E) an episode ended after this chunk step
    firsts: np.ndarray  # (S, E) the first chunk step of an episode
    episode_success: np.ndarray  # (S, E) the episode this step belongs to succeeded (r_s)
    nfe: np.ndarray  # (S, E) the NFE of the chain of this step
    transitions: Transitions
    episodes: list[dict[str, Any]] = field(default_factory=list)
    adaptive: bool = False
    env_steps: int = 0  # environment steps executed, all envs together (Ta per chunk step, fewer at a horizon)
    wall_s: float = 0.0


def chain_log_prob(
    policy: DiffusionPolicy, tables, obs: torch.Tensor, t: Transitions, chain_id: torch.Tensor, num_chains: int, cfg: RLConfig
) -> torch.Tensor:
    """Log-likelihood of whole chains: the sum over each chain's transitions. (num_chains,)"""
    lp = transition_log_prob(policy, tables, obs, t.x_from, t.x_to, t.level_from, t.level_to, cfg)
    return torch.zeros(num_chains, dtype=lp.dtype).index_add_(0, chain_id, lp)


@torch.no_grad()
def sample_chains(
    policy: DiffusionPolicy,
    tables: tuple[torch.Tensor, torch.Tensor],
    obs: torch.Tensor,
    cfg: RLConfig,
    generator: torch.Generator,
    adaptor_critic: AdaptorCritic | None = None,
    fixed: FixedSteps | None = None,
) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, torch.Tensor]]]:
    """Stochastic chains (η = cfg.eta) for a batch of normalised observations (E, obs_dim), on
    ``policy/``'s denoising loop (``run_chain``) with a step that samples and records.

    Strides come from ``fixed`` when given, else from the adaptor (k ~ N(mean, std), j = max(i −
    max(⌊k⌋, 1), 0)). Returns (x at level 0 (E, Tp, Da), NFE (E,), one record per denoising step).
    """
    spec = policy.spec
    records: list[dict[str, torch.Tensor]] = []

    def step(rows: torch.Tensor, xa: torch.Tensor, la: torch.Tensor, done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        oa = obs[rows]
        if fixed is not None:
            j = fixed(oa, xa, la)
            k = logp_k = v_k = torch.zeros(rows.numel())
        else:
            assert policy.adaptor is not None and adaptor_critic is not None
            k, logp_k = policy.adaptor.sample_stride(oa, xa, la, generator)
            v_k = adaptor_critic(oa, xa, la)
            j = next_level(la, k)
        mean, std = transition_distribution(policy.model, tables, oa, xa, la, j, cfg.eta, cfg.std_min)
        noise = torch.randn(xa.shape, generator=generator).clamp(-NOISE_CLAMP, NOISE_CLAMP)
        x_next = mean + std[:, None, None] * noise
        logp = dppo_log_prob(x_next, mean, std, rows=spec.act_steps, clamp=cfg.logprob_clamp)
        records.append(
            {
                "env": rows,
                "pos": done.clone(),
                "x_from": xa,
                "x_to": x_next,
                "level_from": la,
                "level_to": j,
                "logp": logp,
                "stride": k,
                "logp_stride": logp_k,
                "value_stride": v_k,
            }  # fmt: skip
        )
        return x_next, j

    x = initial_noise(obs.shape[0], spec.horizon_steps, spec.action_dim, generator)
    chain = run_chain(x, policy.schedule.num_levels, step, record_levels=False)
    return chain.actions, chain.nfe, records


def collect(
    vec: VecEnv,
    policy: DiffusionPolicy,
    cfg: RLConfig,
    iteration: int,
    adaptive: bool,
    adaptor_critic: AdaptorCritic | None,
    generator: torch.Generator,
) -> Rollout:
    """Run ``cfg.episodes_per_iteration`` episodes in every env to the horizon; record everything."""
    t0 = time.time()
    spec = policy.spec
    chunk_steps = episode_chunk_steps(cfg.horizon, spec.task, spec.act_steps)
    chunks = len(chunk_steps)
    n_env = cfg.n_envs
    s_total = chunks * cfg.episodes_per_iteration
    sched = policy.schedule
    tables = (sched.level_timesteps(), sched.level_alpha_bars())
    fixed = None if adaptive else FixedSteps(sched, cfg.fixed_steps)
    obs_all = np.zeros((s_total, n_env, spec.obs_dim), np.float32)
    next_all = np.zeros_like(obs_all)
    rewards = np.zeros((s_total, n_env))
    success = np.zeros((s_total, n_env), bool)
    dones = np.zeros((s_total, n_env), bool)
    firsts = np.zeros((s_total, n_env), bool)
    nfe_all = np.zeros((s_total, n_env), np.int64)
    per_step: list[tuple[int, list[dict[str, torch.Tensor]]]] = []
    episodes: list[dict[str, Any]] = []
    env_steps = 0
    for ep in range(cfg.episodes_per_iteration):
        seeds = cfg.env_seed_base + (iteration * cfg.episodes_per_iteration + ep) * n_env + np.arange(n_env)
        obs = vec.reset(seeds)
        for c in range(chunks):
            s = ep * chunks + c
            o = torch.as_tensor(obs, dtype=torch.float32)
            on = policy.normalizer.normalize_obs(o)
            x0, nfe, records = sample_chains(policy, tables, on, cfg, generator, adaptor_critic, fixed)
            actions = policy.normalizer.unnormalize_action(x0.clamp(-1, 1)).numpy()
            n_exec = chunk_steps[c]
            next_obs, rew, succ = vec.step(actions[:, :n_exec])
            env_steps += n_exec * n_env
            obs_all[s], next_all[s] = on.numpy(), policy.normalizer.normalize_obs(torch.as_tensor(next_obs, dtype=torch.float32)).numpy()
            rewards[s], success[s], nfe_all[s] = rew, succ, nfe.numpy()
            firsts[s] = c == 0
            dones[s] = c == chunks - 1
            per_step.append((s, records))
            obs = next_obs
        block = slice(ep * chunks, (ep + 1) * chunks)
        for e in range(n_env):
            episodes.append(
                {
                    "seed": int(seeds[e]),
                    "return": float(rewards[block, e].sum()),
                    "success": bool(success[block, e].any()),
                    "nfe_mean": float(nfe_all[block, e].mean()),
                }  # fmt: skip
            )
    episode_success = np.zeros_like(success)
    for ep in range(cfg.episodes_per_iteration):
        block = slice(ep * chunks, (ep + 1) * chunks)
        episode_success[block] = success[block].any(axis=0, keepdims=True)
    return Rollout(
        obs=torch.from_numpy(obs_all),
        next_obs=torch.from_numpy(next_all),
        rewards=rewards,
        success=success,
        dones=dones,
        firsts=firsts,
        episode_success=episode_success,
        nfe=nfe_all,
        transitions=_flatten(per_step, torch.from_numpy(nfe_all)),
        episodes=episodes,
        adaptive=adaptive,
        env_steps=env_steps,
        wall_s=time.time() - t0,
    )


def _flatten(per_step: list[tuple[int, list[dict[str, torch.Tensor]]]], nfe: torch.Tensor) -> Transitions:
    cols: dict[str, list[torch.Tensor]] = {}
    steps: list[torch.Tensor] = []
    for s, records in per_step:
        for r in records:
            steps.append(torch.full_like(r["env"], s))
            for k, v in r.items():
                cols.setdefault(k, []).append(v)
    cat = {k: torch.cat(v) for k, v in cols.items()}
    step = torch.cat(steps)
    return Transitions(
        step=step,
        env=cat["env"],
        pos=cat["pos"],
        length=nfe[step, cat["env"]],
        x_from=cat["x_from"],
        x_to=cat["x_to"],
        level_from=cat["level_from"],
        level_to=cat["level_to"],
        logp=cat["logp"],
        stride=cat["stride"],
        logp_stride=cat["logp_stride"],
        value_stride=cat["value_stride"],
    )


def episode_chunk_steps(horizon: int | None, task: str, act_steps: int) -> list[int]:
    """The env steps each action chunk of one episode executes: Ta each, the last one cut at the
    horizon (``horizon``, or the task's when None)."""
    from d3p_sim import get_task

    h = horizon or get_task(task).horizon
    return [min(act_steps, h - c) for c in range(0, h, act_steps)]
