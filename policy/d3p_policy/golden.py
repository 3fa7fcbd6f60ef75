"""Golden outputs: a checkpoint's action chunks for fixed observations and seeds, which the
repository pins (``tests/golden/checkpoints.safetensors``, written by
``scripts/tooling/make_golden.py``) so that a change in the math, the checkpoint format or the
normaliser shows as a changed chunk. The helpers here are what the pinning script and the tests
share: which samplers a checkpoint is pinned under, its observations, and the chunks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

SAMPLERS = ("fixed:10", "fixed:3", "fixed:1", "d3p")
STUDENT_SAMPLERS = ("cp:1", "cp:3", "cp:5")  # a consistency student samples only with cp:K
N_OBS = 4
SEED = 1234


def samplers_of(policy) -> tuple[str, ...]:
    """The samplers a checkpoint is pinned under: cp:K for a consistency student; fixed:K for any
    other, and d3p where it has an adaptor."""
    if policy.model.config.consistency:
        return STUDENT_SAMPLERS
    return SAMPLERS if policy.adaptor is not None else SAMPLERS[:3]


def golden_observations(policy, n: int = N_OBS, seed: int = 0) -> np.ndarray:
    """(n, obs_dim) raw observations inside the training range (10–90 % of each dimension)."""
    lo, hi = policy.normalizer.obs_min.numpy(), policy.normalizer.obs_max.numpy()
    u = np.random.default_rng(seed).uniform(0.1, 0.9, size=(n, lo.size)).astype(np.float32)
    return (lo + (hi - lo) * u).astype(np.float32)


def chunks(policy, obs: np.ndarray, sampler: str) -> tuple[np.ndarray, np.ndarray]:
    """(actions (n, Tp, Da), nfe (n,)) for ``sampler``; row i's initial noise comes from seed
    ``SEED + i``, as a served request with ``seed=SEED + i`` draws it."""
    out = [policy.sample(o[None], sampler, generator=torch.Generator().manual_seed(SEED + i)) for i, o in enumerate(obs)]
    actions = np.concatenate([a for a, _ in out]).astype(np.float32)
    return actions, np.asarray([int(c.nfe[0]) for _, c in out], dtype=np.int64)


IN_PROGRESS_FILE = "in-progress.txt"


def in_progress(root: Path) -> set[str]:
    """The runs under ``root`` still training, which commit their resume state so that a later
    session resumes them: one folder name per line of ``root/in-progress.txt`` (``#`` starts a
    comment). Their weights change at every checkpoint, so they are pinned when they finish."""
    path = root / IN_PROGRESS_FILE
    if not path.exists():
        return set()
    names = {line.split("#", 1)[0].strip() for line in path.read_text().splitlines()}
    return {n for n in names if n}


def checkpoints(root: Path) -> list[Path]:
    """Every finished checkpoint folder under ``root``: one with a manifest, not in progress."""
    running = in_progress(root)
    return sorted(p.parent for p in root.glob("*/manifest.json") if p.parent.name not in running)
