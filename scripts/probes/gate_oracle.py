"""Where the denoising steps matter on the controlled task (``d3p_sim.gate``): fixed step counts
against allocations that choose the count by the phase the mass is in, on one BC policy.

Probe of 2026-12-21. Finding, on checkpoints/gate-bc (200 episodes per row, seeds 100000–100199):
one step everywhere succeeds in 60% of episodes. Three steps in the "turn" phase (from the decision
line to the wall, steering for the chosen gate) and one everywhere else succeed in 93.5% at a mean
NFE of 1.49, and two there give 89% at 1.27: more than ten steps everywhere (82.5%) or two
everywhere (88%). The reverse, two
steps except one in the turn, gives 50.5%. Ten steps at the decision itself only (the bimodal chunk)
do not help: a one-step sample picks a gate there well enough, and it is the steering after that
it gets wrong. This is the allocation an adaptor should learn here.

    .venv/bin/python scripts/probes/gate_oracle.py checkpoints/gate-bc --episodes 200 --out results/bc/gate/oracle.json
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    result = run(args.checkpoint, args.episodes, args.seed)
    result["command"] = "scripts/probes/gate_oracle.py " + " ".join(
        [str(args.checkpoint), "--episodes", str(args.episodes), "--seed", str(args.seed)] + (["--out", str(args.out)] if args.out else [])
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
