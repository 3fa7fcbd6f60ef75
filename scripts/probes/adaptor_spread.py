"""How much does a D3P adaptor's stride vary from state to state, and does it change the step count?

Probe of issue 35, item 4. The served D3P sampler takes the adaptor's mean stride (⌊k⌋ levels down,
at least one), so an adaptor whose mean moves with the state but never across an integer boundary
serves the same chain everywhere: its NFE cannot correlate with anything. This runs the adaptor on
states of the policy's own demonstrations (a random subset, each with its own initial noise) and
reports, per step of the chain, the spread of the mean stride over the states, the NFE histogram of
the served sampler (deterministic stride) and of the rollout's stride (drawn from the adaptor's
Gaussian, η = 0 here: the base's noise does not change the levels the adaptor picks from a given
x, only which x it sees).

Finding, 2026-12-25 (square-d3p-human-v3-s0 on 4,000 states of data/square-human-v3.hdf5, tuning
seed 110000; 45 s beside a training run): the served chain takes two steps on every state, 10 → 4
→ 0 on 78% and 10 → 5 → 0 on 22%. The top-level mean stride spans 5.30–6.86 (std 0.28): it varies
with the state, but only within the band whose floor keeps the chain at two steps. Strides drawn
as in a rollout give 2 steps on 84%, 3 on 15%. ``results/rl/square/d3p-human-v3-s0/adaptor-spread.json``.

    .venv/bin/python scripts/probes/adaptor_spread.py checkpoints/square-d3p-human-v3-s0 \\
        data/square-human-v3.hdf5 --states 4000 --seed 110000 \\
        --out results/rl/square/d3p-human-v3-s0/adaptor-spread.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from d3p_policy import load_checkpoint
from d3p_policy.networks import next_level
from d3p_policy.sampling import AdaptorStrides, sample_chain
from d3p_training.data import read_dataset


class Recorder:
    """D3P's served stride rule (``AdaptorStrides`` with the mean stride) that also keeps, per chain
    step, the mean stride of every row still denoising and the level it was asked at."""

    def __init__(self, adaptor):
        self.adaptor = adaptor
        self.steps: list[tuple[np.ndarray, np.ndarray]] = []  # (levels, mean strides) per call

    def __call__(self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        mean, _ = self.adaptor(obs, x, level)
        self.steps.append((level.cpu().numpy().copy(), mean.cpu().numpy().copy()))
        return next_level(level, mean)


def stats(x: np.ndarray) -> dict[str, float]:
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()), "max": float(x.max())}


def histogram(nfe: np.ndarray) -> dict[str, int]:
    values, counts = np.unique(nfe, return_counts=True)
    return {str(int(v)): int(c) for v, c in zip(values, counts)}


@torch.no_grad()
def spread(policy, obs: np.ndarray, seed: int) -> dict:
    """The adaptor on raw observations (B, obs_dim): the served chains' NFE histogram and first
    levels, the mean stride's spread per chain step, and the rollout stride's NFE histogram."""
    if policy.adaptor is None:
        raise ValueError("the checkpoint has no adaptor: this probe reads a D3P policy")
    on = policy.normalizer.normalize_obs(torch.as_tensor(obs, dtype=torch.float32))
    rec = Recorder(policy.adaptor)
    served = sample_chain(policy.model, policy.schedule, on, rec, eta=0.0, generator=torch.Generator().manual_seed(seed))
    per_step = [{"step": i, "rows": int(len(m)), "levels": histogram(lv), "mean_stride": stats(m)} for i, (lv, m) in enumerate(rec.steps)]
    first = np.array([levels[1] for levels in served.levels])  # each chain's level after its first step
    drawn = AdaptorStrides(policy.adaptor, deterministic=False, generator=torch.Generator().manual_seed(seed + 1))
    rollout = sample_chain(policy.model, policy.schedule, on, drawn, eta=0.0, generator=torch.Generator().manual_seed(seed))
    return {
        "states": int(len(obs)),
        "served_nfe": histogram(served.nfe.cpu().numpy()),
        "served_first_level": histogram(first),
        "per_step": per_step,
        "adaptor_std": float(policy.adaptor.log_std.exp()),
        "drawn_stride_nfe": histogram(rollout.nfe.cpu().numpy()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset", help="demonstrations in the policy's observation keys (robomimic HDF5)")
    ap.add_argument("--states", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=110000)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    t0 = time.time()
    policy = load_checkpoint(a.checkpoint)
    episodes, _ = read_dataset(a.dataset, policy.spec.obs_keys)
    obs = np.concatenate([e.flat_obs(policy.spec.obs_keys) for e in episodes])
    idx = np.random.default_rng(a.seed).choice(len(obs), min(a.states, len(obs)), replace=False)
    out = {"checkpoint": a.checkpoint, "dataset": a.dataset, "seed": a.seed, **spread(policy, obs[idx], a.seed)}
    out["wall_s"] = round(time.time() - t0, 1)
    text = json.dumps(out, indent=1)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
