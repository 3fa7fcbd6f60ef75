"""Write tests/golden/checkpoints.safetensors: the committed checkpoints' action chunks for fixed
observations and seeds, which tests/test_golden.py pins.

    .venv/bin/python scripts/make_golden.py                  # every checkpoint
    .venv/bin/python scripts/make_golden.py can-d3p-s1       # only these; the other pins are kept

Rerun it only when a checkpoint is added or replaced on purpose (and say so in the commit): any
other change to these numbers is a regression in the math, the checkpoint format or the
normaliser. Name the new or replaced checkpoints: recomputing every pin on another CPU moves them
all by float noise (up to 1.7e-5 between two x86 machines) and hides which one changed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from d3p_policy import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "golden" / "checkpoints.safetensors"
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


def checkpoints() -> list[Path]:
    return sorted(p.parent for p in (ROOT / "checkpoints").glob("*/manifest.json"))


def main() -> None:
    p = argparse.ArgumentParser(description="Pin the committed checkpoints' golden action chunks.")
    p.add_argument("names", nargs="*", help="checkpoint folders to (re)compute; the others keep their pins (default: all)")
    names = p.parse_args().names
    present = {d.name: d for d in checkpoints()}
    unknown = sorted(set(names) - set(present))
    if unknown:
        raise SystemExit(f"no checkpoint with a manifest under checkpoints/ named {', '.join(unknown)}")
    tensors: dict[str, np.ndarray] = {}
    if names:  # keep every other checkpoint's pins as they are; drop those of removed checkpoints
        tensors = {k: v for k, v in load_file(str(OUT)).items() if k.split("/")[0] in present and k.split("/")[0] not in names}
    for d in [present[n] for n in names] if names else list(present.values()):
        policy = load_checkpoint(d)
        obs = golden_observations(policy)
        tensors[f"{d.name}/obs"] = obs
        for sampler in samplers_of(policy):
            actions, nfe = chunks(policy, obs, sampler)
            tensors[f"{d.name}/{sampler}/actions"] = actions
            tensors[f"{d.name}/{sampler}/nfe"] = nfe
        print(f"{d.name}: {', '.join(samplers_of(policy))}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(OUT))
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(tensors)} tensors)")


if __name__ == "__main__":
    main()
