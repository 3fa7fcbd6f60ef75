"""Does the action-gap signal alone find where the steps matter on ``gate``? (issue 35, item 5)

Rolls the base policy out with ten fixed steps for ``--episodes`` episodes (the observations a
stage-1 rollout would give), warm-starts a fresh adaptor on them at each ``--budget``
(``d3p_training.rl.warmstart``), saves it as a D3P checkpoint and measures where it spends its
steps, with no RL at all, on ``--eval-episodes`` episodes from ``--eval-seed``
(``d3p_training.trace.phase_allocation``: success, NFE per phase, critical over rest).

    .venv/bin/python scripts/probes/warm_start_gate.py --budget 1.3 --budget 1.5 --budget 2 \
        --out results/rl/gate/probes/warm-start-tuning.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from d3p_policy import load_checkpoint, save_checkpoint
from d3p_sim import make_env, run_episode
from d3p_training.evaluate import LocalPolicy
from d3p_training.rl.warmstart import warm_start_adaptor
from d3p_training.trace import phase_allocation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=Path("checkpoints/gate-bc"))
    ap.add_argument("--budget", type=float, action="append", required=True)
    ap.add_argument("--episodes", type=int, default=32, help="base-policy episodes whose observations it reads")
    ap.add_argument("--seed", type=int, default=10_000_000, help="their first seed (the training episodes' range)")
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--eval-seed", type=int, default=100_000)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(2)
    t0 = time.time()
    base = load_checkpoint(args.checkpoint)
    env = make_env(base.spec.task)
    obs: list[np.ndarray] = []
    for s in range(args.seed, args.seed + args.episodes):
        run_episode(env, LocalPolicy(base, "fixed:10", s), seed=s, on_chunk=lambda t, o, solved: obs.append(np.asarray(o)) or {})
    env.close()
    o = base.normalizer.normalize_obs(torch.as_tensor(np.stack(obs), dtype=torch.float32))
    rows = []
    for budget in args.budget:
        torch.manual_seed(0)
        policy = base.with_adaptor(10.0, 0.7)
        ws = warm_start_adaptor(policy, o, budget, max_observations=2048, draws=4, seed=0)
        with tempfile.TemporaryDirectory() as tmp:
            save_checkpoint(policy, tmp, provenance={"note": "warm-start probe"}, adaptor_trained=True)
            alloc = phase_allocation(tmp, "d3p", args.eval_episodes, args.eval_seed)
        alloc.pop("checkpoint")
        rows.append({"budget": budget, "warm_start": ws.to_dict(), "allocation": alloc})
        print(json.dumps(rows[-1]), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "wall_s": round(time.time() - t0, 1), "args": vars(args)}, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
