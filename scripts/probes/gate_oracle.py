"""Where the denoising steps matter on the controlled task (``d3p_sim.gate``): fixed step counts
against allocations that choose the count by the phase the mass is in, on one BC policy.

Probe of 2026-12-21. Finding, on checkpoints/gate-bc, 200 held-out episodes per row (seeds
400000–400199; the task's design was settled looking at seeds 100000–100199, where the same rows
read 60 / 93.5 / 82.5 / 50.5%). One step everywhere succeeds in 50.5% of episodes. Two steps in
the "turn" phase (from the decision line to the wall, steering for the chosen gate) and one
everywhere else succeed in 88% at a mean NFE of 1.29. That is as many as two or three steps
everywhere (87.5%, 88.5%) and more than ten (78%). The reverse, two steps except one in the turn,
gives 44.5%. Ten steps at the decision itself only (the bimodal chunk) give 50%: a one-step sample
picks a gate there well enough, and it is the steering after that it gets wrong. This is the
allocation an adaptor should learn here. A later probe (``gate_signal.py``, same day) found a
second critical phase, the first chunk ("start"), and measures the allocations under both
samplers; its table is the one docs/training.md quotes.

With ``--sampler``, a policy's own allocation instead: its mean NFE in each phase. Finding, same
day: D3P as implemented does not learn it (gate-d3p-s0, seeds 400000–400099: NFE 3.98 in the
turn, 3.92 before it, 5.40 in the goal); the recipe of docs/training.md ("An adaptor that
allocates") does (critical over rest 2.62 and 2.11; docs/results-notes.md).

    .venv/bin/python scripts/probes/gate_oracle.py checkpoints/gate-bc --episodes 200 --seed 400000 --out results/bc/gate-heldout/oracle.json
    .venv/bin/python scripts/probes/gate_oracle.py checkpoints/gate-d3p-s0 --sampler d3p --episodes 100 --seed 400000 \
        --out results/rl/gate/d3p-s0/nfe-by-phase-heldout.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from d3p_sim import Chunk, gate, make_env, run_episode

# (name, steps outside the phases, steps inside them, the phases); a fixed count has no phases.
ALLOCATIONS: list[tuple[str, int, int, tuple[str, ...]]] = [
    ("fixed:10", 10, 10, ()),
    ("fixed:3", 3, 3, ()),
    ("fixed:2", 2, 2, ()),
    ("fixed:1", 1, 1, ()),
    ("1, 10 at the decision", 1, 10, ("decide",)),
    ("1, 2 in the turn", 1, 2, ("turn",)),
    ("1, 3 in the turn", 1, 3, ("turn",)),
    ("1, 2 at the start and in the turn", 1, 2, gate.CRITICAL),
    ("2, 1 in the turn (reversed)", 2, 1, ("turn",)),
]


def deciding(obs: np.ndarray) -> bool:
    """The chunk asked for here holds the turn: within a chunk (4 steps) of the decision line, not turned yet."""
    return -4 * gate.SPEED <= float(obs[0]) - gate.DECIDE_X <= gate.SPEED and abs(float(obs[3])) < 0.25


def phase_of(obs: np.ndarray) -> str:
    return "decide" if deciding(obs) else gate.phase(obs)


def allocated(policy, outside: int, inside: int, phases: tuple[str, ...], seed: int) -> Callable[[np.ndarray], Chunk]:
    """One episode's policy: ``inside`` steps in ``phases``, ``outside`` elsewhere, one noise stream per count."""
    from d3p_training.evaluate import LocalPolicy

    streams = {k: LocalPolicy(policy, f"fixed:{k}", seed + i) for i, k in enumerate(sorted({outside, inside}))}

    def act(obs: np.ndarray) -> Chunk:
        return streams[inside if phase_of(obs) in phases else outside](obs)

    return act


def run(checkpoint: Path, episodes: int, seed: int) -> dict:
    import torch

    from d3p_policy import load_checkpoint

    torch.set_num_threads(1)
    policy = load_checkpoint(checkpoint)
    env = make_env(policy.spec.task)
    rows = []
    for name, outside, inside, phases in ALLOCATIONS:
        t0 = time.time()
        eps = [run_episode(env, allocated(policy, outside, inside, phases, s), seed=s) for s in range(seed, seed + episodes)]
        nfe = [float(np.mean([c["nfe"] for c in e.chunks])) for e in eps]
        rows.append(
            {
                "allocation": name,
                "success_rate": float(np.mean([e.success for e in eps])),
                "return_mean": float(np.mean([e.total_return for e in eps])),
                "nfe_mean": float(np.mean(nfe)),
                "episodes": [{"seed": e.seed, "success": e.success, "return": e.total_return, "nfe": n} for e, n in zip(eps, nfe)],
                "wall_time_s": round(time.time() - t0, 1),
            }
        )
        print(f"{name:>28}: success {rows[-1]['success_rate']:.1%}  return {rows[-1]['return_mean']:.1f}  NFE {rows[-1]['nfe_mean']:.2f}")
    return {"checkpoint": str(checkpoint), "seed": seed, "episodes": episodes, "rows": rows}


def nfe_by_phase(checkpoint: Path, sampler: str, episodes: int, seed: int) -> dict:
    """A policy's own allocation: ``d3p_training.trace.phase_allocation``."""
    from d3p_training.trace import phase_allocation

    return phase_allocation(checkpoint, sampler, episodes, seed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--sampler", default=None, help="instead of the allocations: this sampler's own NFE by phase (e.g. d3p)")
    args = ap.parse_args()
    if args.sampler:
        r = nfe_by_phase(args.checkpoint, args.sampler, args.episodes, args.seed)
        r["command"] = (
            f"scripts/probes/gate_oracle.py {args.checkpoint} --sampler {args.sampler} --episodes {args.episodes} --seed {args.seed}"
        )
        r["command"] += f" --out {args.out}" if args.out else ""
        print(json.dumps(r, indent=1))
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(r, indent=1) + "\n")
        return
    result = run(args.checkpoint, args.episodes, args.seed)
    result["command"] = "scripts/probes/gate_oracle.py " + " ".join(
        [str(args.checkpoint), "--episodes", str(args.episodes), "--seed", str(args.seed)] + (["--out", str(args.out)] if args.out else [])
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
