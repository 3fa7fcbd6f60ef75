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
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from d3p_policy import DiffusionPolicy, NetworkConfig, NoiseSchedule, Normalizer, PolicySpec, save_checkpoint
from d3p_policy.losses import ddpm_loss
from d3p_sim import OBS_KEYS, get_task

from .data import make_chunks, read_dataset
from .provenance import git_revision, provenance
from .resume import SupervisedRun


@dataclass
class BCConfig:
    """Every knob of a behaviour-cloning run."""

    dataset: Path  # robomimic-layout HDF5 file
    out: Path  # checkpoint directory (also holds the resume state and log.csv)
    task: str  # lift | can | square
    iterations: int = 60_000  # gradient steps
    batch_size: int = 256
    lr: float = 3e-4  # peak learning rate, cosine-decayed to lr_min
    lr_min: float = 1e-5
    weight_decay: float = 1e-6
    ema_decay: float = 0.999  # EMA of the weights; the checkpoint ships the EMA copy
    ema_start: int = 1_000  # iterations before the EMA starts tracking
    hidden_dim: int = 512
    num_blocks: int = 1
    checkpoint_every: int = 5_000
    log_every: int = 200
    seed: int = 0
    canonical_quats: bool = True  # one sign per quaternion observation (see Normalizer)
    threads: int = 1  # torch intra-op threads
    device: str = "cpu"
    command: list[str] = field(default_factory=list)  # recorded in the manifest's provenance


def _build_policy(cfg: BCConfig, normalizer: Normalizer, obs_shapes: dict[str, list[int]]) -> DiffusionPolicy:
    task = get_task(cfg.task)
    spec = PolicySpec(cfg.task, OBS_KEYS, obs_shapes, task.action_dim, task.horizon_steps, task.act_steps)
    net = NetworkConfig(spec.obs_dim, task.action_dim, task.horizon_steps, cfg.hidden_dim, cfg.num_blocks)
    return DiffusionPolicy(spec, net, normalizer, NoiseSchedule())


def _lr_at(cfg: BCConfig, step: int) -> float:
    frac = min(step / max(cfg.iterations, 1), 1.0)
    return float(cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + np.cos(np.pi * frac)))


def train_bc(cfg: BCConfig) -> dict:
    """Train (or resume) a BC policy; returns a summary dict."""
    torch.set_num_threads(cfg.threads)
    revision = git_revision()  # the code this run executes, whatever is committed while it trains
    episodes, _ = read_dataset(cfg.dataset, OBS_KEYS)
    task = get_task(cfg.task)
    obs_np, chunks_np = make_chunks(episodes, OBS_KEYS, task.horizon_steps)
    if obs_np.shape[1] != task.obs_dim:
        raise ValueError(f"dataset observations have {obs_np.shape[1]} dims, task {cfg.task} expects {task.obs_dim}")
    obs_shapes = {k: list(episodes[0].obs[k].shape[1:]) for k in OBS_KEYS}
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
    run = SupervisedRun(cfg.out, model, ema, opt, gen)
    step, elapsed = run.step, run.elapsed
    log_f, log = run.open_log(["iteration", "loss", "lr", "elapsed_s"])

    def checkpoint(final: bool = False) -> None:
        policy_ema = _build_policy(cfg, normalizer, obs_shapes)
        policy_ema.model.load_state_dict(ema.state_dict() if step >= cfg.ema_start else model.state_dict())
        prov = provenance(cfg.command, wall_time_s=elapsed, revision=revision)
        prov.update({"stage": "bc", "iterations": step, "final": final, "config": _jsonable(asdict(cfg))})
        prov["dataset"] = {"path": str(cfg.dataset), "episodes": len(episodes), "samples": int(obs_np.shape[0])}
        save_checkpoint(policy_ema, cfg.out, provenance=prov)
        run.save(step, elapsed)

    n = obs_t.shape[0]
    running = None  # mean loss over the current log window
    window: list[float] = []
    bar = tqdm(total=cfg.iterations, initial=step, desc=f"bc {cfg.task}", unit="it", mininterval=2.0)
    t_last = time.time()
    try:
        while step < cfg.iterations:
            for g in opt.param_groups:
                g["lr"] = _lr_at(cfg, step)
            idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).to(cfg.device)
            loss = ddpm_loss(model, act_t[idx], obs_t[idx], alpha_bars, generator=gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            with torch.no_grad():
                if step == cfg.ema_start:
                    ema.load_state_dict(model.state_dict())
                elif step > cfg.ema_start:
                    for pe, pm in zip(ema.parameters(), model.parameters()):
                        pe.lerp_(pm, 1 - cfg.ema_decay)
            window.append(loss.item())
            now = time.time()
            elapsed += now - t_last
            t_last = now
            bar.update(1)
            if step % cfg.log_every == 0:
                running = float(np.mean(window))
                window.clear()
                log.writerow([step, f"{running:.5f}", f"{_lr_at(cfg, step):.2e}", f"{elapsed:.1f}"])
                log_f.flush()
                bar.set_postfix(loss=f"{running:.4f}")
            if step % cfg.checkpoint_every == 0 and step < cfg.iterations:
                checkpoint()
        checkpoint(final=True)
    finally:
        bar.close()
        log_f.close()
    return {"iterations": step, "loss": running, "wall_time_s": round(elapsed, 1), "out": str(cfg.out)}


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=str))
