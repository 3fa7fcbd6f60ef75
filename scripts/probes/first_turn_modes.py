"""Which way a Square policy's first chunk turns the wrist, sampled many times per start, at K steps.

Probe of 2026-12-24 (issue 35, item 2). The human-style demonstrations draw, per episode, one of
the two grasps pi apart where both fit, so from those starts the first wrist turn is bimodal: toward
the rule's grasp or toward the other one, the opposite way. A sampler that averages the two modes
commands no turn. This probe asks, from each start, for many first chunks at once (one batch, one
noise draw each) and sorts them by the mean rotation they command about z over the Ta executed
actions: toward the rule's grasp, toward the other side, or too small to call (|mean| below
``--still``). It splits the starts as ``square_yaw_breakdown.py --two-grasps`` does: where both
grasps fit (the choice is in the data) and where only the rule's does (any turn the other way is a
prior that ignores the nut).

    .venv/bin/python scripts/probes/first_turn_modes.py --checkpoint checkpoints/square-bc-human-v2 \\
        --seed 110000 --starts 60 --out /tmp/modes.json

Start seeds default to the tuning range (110000+), not the seeds frontiers are reported on.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np


def first_turns(checkpoint: str, seeds: list[int], samplers: list[str], draws: int, still: float) -> dict:
    import torch

    from d3p_policy import load_checkpoint
    from d3p_sim import TaskEnv
    from d3p_training.experts import Expert, ExpertConfig, SquareExpert, _yaw_of

    policy = load_checkpoint(checkpoint)
    if policy.spec.task != "square":
        raise SystemExit(f"{checkpoint} is a {policy.spec.task} policy; this probe reads Square's grasps")
    env = TaskEnv("square")
    expert = SquareExpert(ExpertConfig(style="human", grasp_yaw="current"))
    ta = policy.spec.act_steps
    rows = []
    for seed in seeds:
        obs = env.reset(seed=seed)
        raw = env.raw
        nut_yaw = _yaw_of(raw.sim.data.body_xmat[raw.obj_body_id[raw.nuts[0].name]].reshape(3, 3))
        wrist = _yaw_of(Expert.eef(env)[1])
        rule = expert._rule_grasp(nut_yaw, wrist)
        both = expert._other_grasp(rule) != rule
        toward_rule = math.copysign(1.0, rule - wrist)
        row = {"seed": seed, "nut_yaw": nut_yaw, "rule_grasp": rule, "both_fit": bool(both), "by_sampler": {}}
        batch = np.repeat(np.asarray(obs, dtype=np.float32)[None], draws, axis=0)
        for sampler in samplers:
            gen = torch.Generator().manual_seed(seed)
            actions, _ = policy.sample(batch, sampler, generator=gen)
            turn = np.asarray(actions)[:, :ta, 5].mean(axis=1) * toward_rule  # > 0: toward the rule's grasp
            row["by_sampler"][sampler] = {
                "rule": float((turn >= still).mean()),
                "other": float((turn <= -still).mean()),
                "still": float((np.abs(turn) < still).mean()),
                "turn_mean": float(turn.mean()),
            }
        rows.append(row)
    env.close()
    summary = {}
    for name, want in (("both grasps fit", True), ("rule's grasp only", False)):
        group = [r for r in rows if r["both_fit"] == want]
        summary[name] = {"starts": len(group)}
        for sampler in samplers:
            if group:
                summary[name][sampler] = {
                    k: round(float(np.mean([r["by_sampler"][sampler][k] for r in group])), 3) for k in ("rule", "other", "still")
                }
    return {"summary": summary, "rows": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seed", type=int, default=110_000, help="first start seed (default: the tuning range)")
    p.add_argument("--starts", type=int, default=60, help="how many starts, seeds seed .. seed + starts - 1")
    p.add_argument("--sampler", action="append", help="samplers to compare (default fixed:10, fixed:2, fixed:1)")
    p.add_argument("--draws", type=int, default=256, help="first chunks sampled per start and sampler")
    p.add_argument("--still", type=float, default=0.1, help="a mean z-rotation command below this is no turn")
    p.add_argument("--out", type=Path, help="write the summary and the per-start rows here")
    args = p.parse_args()
    samplers = args.sampler or ["fixed:10", "fixed:2", "fixed:1"]
    t0 = time.time()
    result = first_turns(args.checkpoint, [args.seed + i for i in range(args.starts)], samplers, args.draws, args.still)
    result["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    result["wall_s"] = round(time.time() - t0, 1)
    for name, s in result["summary"].items():
        print(f"{name}: {s['starts']} starts")
        for sampler in samplers:
            if sampler in s:
                v = s[sampler]
                print(f"  {sampler:9s} toward the rule's grasp {v['rule']:.0%}, the other way {v['other']:.0%}, no turn {v['still']:.0%}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
