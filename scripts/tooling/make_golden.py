"""Write tests/golden/checkpoints.safetensors: the committed checkpoints' action chunks for fixed
observations and seeds, which tests/test_golden.py pins.

    .venv/bin/python scripts/tooling/make_golden.py                  # every checkpoint
    .venv/bin/python scripts/tooling/make_golden.py can-d3p-s1       # only these; the other pins are kept

Rerun it only when a checkpoint is added or replaced on purpose (and say so in the commit): any
other change to these numbers is a regression in the math, the checkpoint format or the
normaliser. Name the new or replaced checkpoints: recomputing every pin on another CPU moves them
all by float noise (up to 1.7e-5 between two x86 machines) and hides which one changed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from d3p_policy import load_checkpoint
from d3p_policy.golden import checkpoints as checkpoints_under
from d3p_policy.golden import chunks, golden_observations, samplers_of

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "tests" / "golden" / "checkpoints.safetensors"


def checkpoints() -> list[Path]:
    return checkpoints_under(ROOT / "checkpoints")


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
