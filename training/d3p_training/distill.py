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
from dataclasses import asdict, replace

import torch

from d3p_policy import DiffusionPolicy, load_checkpoint, read_manifest, resolve_device, save_checkpoint
from d3p_policy.consistency import Levels, ctm_loss, default_huber_c, dsm_loss, sample_levels, student_from_teacher

from .bc import _jsonable
from .configs import DistillConfig
from .data import make_chunks, read_dataset
from .provenance import git_revision, provenance
from .resume import SupervisedRun, data_fingerprint, supervised_identity
from .supervised import fit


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
    cfg = replace(cfg, device=resolve_device(cfg.device))
    torch.set_num_threads(cfg.threads)
    revision = git_revision()
    teacher_digest = read_manifest(cfg.teacher)["weights"]["sha256"]
    teacher_policy = load_checkpoint(cfg.teacher, device=cfg.device)
    if teacher_policy.model.config.consistency:
        raise ValueError(f"{cfg.teacher} is already a consistency student; distil its diffusion-policy teacher instead")
    spec = teacher_policy.spec
    episodes, _ = read_dataset(cfg.dataset, spec.obs_keys)
    obs_np, chunks_np = make_chunks(episodes, spec.obs_keys, spec.horizon_steps)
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
    data = {"data_sha256": data_fingerprint(obs_np, chunks_np), "samples": int(obs_np.shape[0]), "teacher_sha256": teacher_digest}
    run = SupervisedRun(cfg.out, model, ema, opt, gen, supervised_identity(cfg, **data))
    n = obs_t.shape[0]

    def step_loss() -> dict[str, torch.Tensor]:
        idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).to(cfg.device)
        obs, x0 = obs_t[idx], act_t[idx]
        i_dsm = torch.randint(1, n_levels + 1, (cfg.batch_size,), generator=gen).to(cfg.device)
        i, s = (v.to(cfg.device) for v in sample_levels(n_levels, cfg.batch_size, gen))
        noise_dsm = torch.randn(x0.shape, generator=gen).to(cfg.device)
        noise_ctm = torch.randn(x0.shape, generator=gen).to(cfg.device)
        dsm = dsm_loss(model, levels, obs, x0, i_dsm, noise_dsm, c)
        ctm = ctm_loss(model, model, teacher, levels, obs, x0, i, s, noise_ctm, c)  # target: the student, no gradient
        return {"loss": cfg.w_dsm * dsm + cfg.w_ctm * ctm, "dsm": dsm, "ctm": ctm}

    def save(step: int, elapsed: float, final: bool) -> None:
        student = _student_policy(teacher_policy)
        student.model.load_state_dict(ema.state_dict())
        prov = provenance(cfg.command, wall_time_s=elapsed, revision=revision)
        prov.update({"stage": "consistency distillation", "iterations": step, "final": final, "config": _jsonable(asdict(cfg))})
        prov["teacher"] = {"path": str(cfg.teacher), "sha256": teacher_digest}
        prov["dataset"] = {"path": str(cfg.dataset), "episodes": len(episodes), "samples": int(obs_np.shape[0])}
        prov["huber_c"] = c
        save_checkpoint(student, cfg.out, provenance=prov)
        run.save(step, elapsed)

    return fit(cfg, run, step_loss, lambda step: lr_at(cfg, step), save, ["loss", "dsm", "ctm"], f"distill {spec.task}")
