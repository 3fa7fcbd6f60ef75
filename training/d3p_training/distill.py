"""Consistency-policy distillation of a diffusion policy (the paper's CP baseline).

The student starts as the teacher (``d3p_policy.consistency.student_from_teacher``) and learns, on
the demonstration dataset, to make long jumps land where the teacher's chain of one-level DDIM
steps lands: w_DSM · DSM + w_CTM · CTM under the pseudo-Huber distance, AdamW, cosine annealing with
warm-up and restarts (SGDR), as the paper's table. The target of the CTM loss is the student itself
under a stop-gradient; the checkpoint ships an EMA of the weights (as BC does) and samples with
``cp:K``. The observations and chunks are normalised with the teacher's statistics, so the student
reads exactly what the teacher reads.

Resumable like BC: ``<out>/resume.safetensors`` + ``resume.json`` hold the model, EMA, optimiser,
step and generator states, rewritten with every checkpoint; rerun the same command to continue.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from d3p_policy import DiffusionPolicy, load_checkpoint, read_manifest, save_checkpoint
from d3p_policy.consistency import Levels, ctm_loss, default_huber_c, dsm_loss, sample_levels, student_from_teacher
from d3p_sim import OBS_KEYS

from .bc import _jsonable
from .data import make_chunks, read_dataset
from .provenance import git_revision, provenance
from .resume import SupervisedRun


@dataclass
class DistillConfig:
    """Every knob of a distillation run (defaults: the paper's CP table, but for its length)."""

    teacher: Path  # the diffusion policy to distil (the paper: the DPPO-fine-tuned one)
    dataset: Path  # robomimic-layout HDF5 file of the teacher's task
    out: Path  # checkpoint directory (also the resume state and log.csv)
    iterations: int = 3_000  # gradient steps
    batch_size: int = 512
    lr: float = 1e-4  # peak learning rate of each cycle
    lr_min: float = 1e-5
    warmup: int = 100  # iterations of linear warm-up at the start of each cycle
    cycle: int = 0  # iterations per cosine cycle; 0 = one cycle over the whole run
    weight_decay: float = 1e-6
    w_dsm: float = 1.0
    w_ctm: float = 1.0
    huber_c: float = 0.0  # pseudo-Huber constant; 0 = 0.00054·√(Tp·Da)
    ema_decay: float = 0.999  # the checkpoint ships this EMA of the weights
    checkpoint_every: int = 500
    log_every: int = 50
    seed: int = 0
    threads: int = 1
    device: str = "cpu"
    command: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.lr_min <= self.lr:
            raise ValueError(f"need 0 < lr_min <= lr, got lr {self.lr}, lr_min {self.lr_min}")
        if self.warmup < 0 or self.cycle < 0 or self.huber_c < 0 or not 0 <= self.ema_decay < 1:
            raise ValueError("warmup, cycle and huber_c must be >= 0 and ema_decay in [0, 1)")


def lr_at(cfg: DistillConfig, step: int) -> float:
    """SGDR with warm-up: each cycle rises linearly from lr_min to lr over ``warmup`` iterations,
    then follows a half cosine down to lr_min; cycles restart every ``cycle`` iterations."""
    period = cfg.cycle or cfg.iterations
    c = step % period
    if c < cfg.warmup:
        return cfg.lr_min + (cfg.lr - cfg.lr_min) * c / cfg.warmup
    frac = (c - cfg.warmup) / max(period - cfg.warmup, 1)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * frac))


def _student_policy(teacher: DiffusionPolicy) -> DiffusionPolicy:
    return DiffusionPolicy(teacher.spec, replace(teacher.model.config, consistency=True), teacher.normalizer, teacher.schedule)


def distill(cfg: DistillConfig) -> dict:
    """Distil (or resume distilling) ``cfg.teacher``; returns a summary dict."""
    torch.set_num_threads(cfg.threads)
    revision = git_revision()
    teacher_digest = read_manifest(cfg.teacher)["weights"]["sha256"]
    teacher_policy = load_checkpoint(cfg.teacher, device=cfg.device)
    if teacher_policy.model.config.consistency:
        raise ValueError(f"{cfg.teacher} is already a consistency student; distil its diffusion-policy teacher instead")
    spec = teacher_policy.spec
    episodes, _ = read_dataset(cfg.dataset, OBS_KEYS)
    obs_np, chunks_np = make_chunks(episodes, OBS_KEYS, spec.horizon_steps)
    if obs_np.shape[1] != spec.obs_dim or chunks_np.shape[2] != spec.action_dim:
        raise ValueError(
            f"{cfg.dataset} has observations of {obs_np.shape[1]} dims and actions of {chunks_np.shape[2]}; "
            f"the teacher ({spec.task}) takes {spec.obs_dim} and {spec.action_dim}"
        )
    norm = teacher_policy.normalizer
    obs_t = norm.normalize_obs(torch.as_tensor(obs_np)).to(cfg.device)
    act_t = norm.normalize_action(torch.as_tensor(chunks_np)).clamp(-1, 1).to(cfg.device)
    teacher = teacher_policy.model.eval().requires_grad_(False)
    levels = Levels.of(teacher_policy.schedule)
    n_levels = teacher_policy.schedule.num_levels
    c = cfg.huber_c or default_huber_c(spec.horizon_steps * spec.action_dim)

    model = student_from_teacher(teacher).to(cfg.device).train()
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    run = SupervisedRun(cfg.out, model, ema, opt, gen)
    step, elapsed = run.step, run.elapsed
    log_f, log = run.open_log(["iteration", "loss", "dsm", "ctm", "lr", "elapsed_s"])

    def checkpoint(final: bool = False) -> None:
        student = _student_policy(teacher_policy)
        student.model.load_state_dict(ema.state_dict())
        prov = provenance(cfg.command, wall_time_s=elapsed, revision=revision)
        prov.update({"stage": "consistency distillation", "iterations": step, "final": final, "config": _jsonable(asdict(cfg))})
        prov["teacher"] = {"path": str(cfg.teacher), "sha256": teacher_digest}
        prov["dataset"] = {"path": str(cfg.dataset), "episodes": len(episodes), "samples": int(obs_np.shape[0])}
        prov["huber_c"] = c
        save_checkpoint(student, cfg.out, provenance=prov)
        run.save(step, elapsed)

    n = obs_t.shape[0]
    window: list[tuple[float, float]] = []
    last: dict[str, float] = {}
    bar = tqdm(total=cfg.iterations, initial=step, desc=f"distill {spec.task}", unit="it", mininterval=2.0)
    t_last = time.time()
    try:
        while step < cfg.iterations:
            for g in opt.param_groups:
                g["lr"] = lr_at(cfg, step)
            idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).to(cfg.device)
            obs, x0 = obs_t[idx], act_t[idx]
            i_dsm = torch.randint(1, n_levels + 1, (cfg.batch_size,), generator=gen).to(cfg.device)
            i, s = (v.to(cfg.device) for v in sample_levels(n_levels, cfg.batch_size, gen))
            noise_dsm = torch.randn(x0.shape, generator=gen).to(cfg.device)
            noise_ctm = torch.randn(x0.shape, generator=gen).to(cfg.device)
            dsm = dsm_loss(model, levels, obs, x0, i_dsm, noise_dsm, c)
            ctm = ctm_loss(model, model, teacher, levels, obs, x0, i, s, noise_ctm, c)  # target: the student, no gradient
            loss = cfg.w_dsm * dsm + cfg.w_ctm * ctm
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            with torch.no_grad():
                for pe, pm in zip(ema.parameters(), model.parameters()):
                    pe.lerp_(pm, 1 - cfg.ema_decay)
            window.append((dsm.item(), ctm.item()))
            now = time.time()
            elapsed += now - t_last
            t_last = now
            bar.update(1)
            if step % cfg.log_every == 0:
                d, t = (float(v) for v in np.mean(window, axis=0))
                window.clear()
                last = {"loss": cfg.w_dsm * d + cfg.w_ctm * t, "dsm": d, "ctm": t}
                log.writerow([step, f"{last['loss']:.6f}", f"{d:.6f}", f"{t:.6f}", f"{lr_at(cfg, step):.2e}", f"{elapsed:.1f}"])
                log_f.flush()
                bar.set_postfix(dsm=f"{d:.4f}", ctm=f"{t:.5f}")
            if step % cfg.checkpoint_every == 0 and step < cfg.iterations:
                checkpoint()
        checkpoint(final=True)
    finally:
        bar.close()
        log_f.close()
    return {"iterations": step, **last, "wall_time_s": round(elapsed, 1), "out": str(cfg.out)}
