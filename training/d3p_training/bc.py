"""Behaviour cloning of the base diffusion policy from demonstrations.

DDPM loss, AdamW with a cosine-decayed learning rate, EMA weights (the EMA copy is what the
checkpoint ships). Resumable: ``<out>/resume.safetensors`` + ``resume.json`` (``d3p_training.resume``)
hold model, EMA, optimiser, step and RNG states, rewritten every ``checkpoint_every`` iterations
together with the policy checkpoint; rerunning the same command continues from them, also in a
fresh clone when they are committed.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, replace

import numpy as np
import torch

from d3p_policy import DiffusionPolicy, NetworkConfig, NoiseSchedule, Normalizer, PolicySpec, resolve_device, save_checkpoint
from d3p_policy.losses import ddpm_loss
from d3p_sim import get_task

from .configs import BCConfig
from .data import make_chunks, read_dataset
from .provenance import git_revision, provenance
from .resume import SupervisedRun, data_fingerprint, supervised_identity
from .supervised import fit


def _build_policy(cfg: BCConfig, normalizer: Normalizer, obs_shapes: dict[str, list[int]]) -> DiffusionPolicy:
    task = get_task(cfg.task)
    spec = PolicySpec(cfg.task, task.obs_keys, obs_shapes, task.action_dim, task.horizon_steps, task.act_steps)
    net = NetworkConfig(spec.obs_dim, task.action_dim, task.horizon_steps, cfg.hidden_dim, cfg.num_blocks)
    return DiffusionPolicy(spec, net, normalizer, NoiseSchedule())


def _lr_at(cfg: BCConfig, step: int) -> float:
    frac = min(step / max(cfg.iterations, 1), 1.0)
    return float(cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + np.cos(np.pi * frac)))


def train_bc(cfg: BCConfig) -> dict:
    """Train (or resume) a BC policy; returns a summary dict."""
    cfg = replace(cfg, device=resolve_device(cfg.device))
    torch.set_num_threads(cfg.threads)
    revision = git_revision()  # the code this run executes, whatever is committed while it trains
    task = get_task(cfg.task)
    episodes, _ = read_dataset(cfg.dataset, task.obs_keys)
    obs_np, chunks_np = make_chunks(episodes, task.obs_keys, task.horizon_steps)
    if obs_np.shape[1] != task.obs_dim:
        raise ValueError(f"dataset observations have {obs_np.shape[1]} dims, task {cfg.task} expects {task.obs_dim}")
    obs_shapes = {k: list(episodes[0].obs[k].shape[1:]) for k in task.obs_keys}
    quats = list(task.quat_slices) if cfg.canonical_quats else []
    normalizer = Normalizer.fit(obs_np, chunks_np.reshape(-1, task.action_dim), quats)
    policy = _build_policy(cfg, normalizer, obs_shapes).to(cfg.device)
    obs_t = normalizer.normalize_obs(torch.as_tensor(obs_np)).to(cfg.device)
    act_t = normalizer.normalize_action(torch.as_tensor(chunks_np)).to(cfg.device)
    alpha_bars = policy.schedule.alpha_bars()

    model = policy.model
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    identity = supervised_identity(cfg, data_sha256=data_fingerprint(obs_np, chunks_np), samples=int(obs_np.shape[0]))
    run = SupervisedRun(cfg.out, model, ema, opt, gen, identity)
    n = obs_t.shape[0]

    def step_loss() -> dict[str, torch.Tensor]:
        idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).to(cfg.device)
        return {"loss": ddpm_loss(model, act_t[idx], obs_t[idx], alpha_bars, generator=gen)}

    def save(step: int, elapsed: float, final: bool) -> None:
        policy_ema = _build_policy(cfg, normalizer, obs_shapes)
        policy_ema.model.load_state_dict(ema.state_dict() if step >= cfg.ema_start else model.state_dict())
        prov = provenance(cfg.command, wall_time_s=elapsed, revision=revision)
        prov.update({"stage": "bc", "iterations": step, "final": final, "config": _jsonable(asdict(cfg))})
        prov["dataset"] = {"path": str(cfg.dataset), "episodes": len(episodes), "samples": int(obs_np.shape[0])}
        save_checkpoint(policy_ema, cfg.out, provenance=prov)
        run.save(step, elapsed)

    return fit(cfg, run, step_loss, lambda step: _lr_at(cfg, step), save, ["loss"], f"bc {cfg.task}", cfg.ema_start)


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=str))
