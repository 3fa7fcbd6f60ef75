"""Where a Square policy turns its wrist: per replayed episode, the wrist's yaw (unwrapped) against
the grasps a style-"human" expert could take from that start.

Probe of 2026-12-24 (issue 35, item 2): the human-style BC policies fail most at nut yaws where
the data holds one grasp only. This tells whether, there, the policy turns toward a grasp the
expert never takes from such a start (past the rule's target, as if for the other grasp, which does
not fit) or reaches the rule's yaw and stalls above the nut.

    .venv/bin/python scripts/probes/wrist_turn.py results/bc/square-human-v2/episodes-fixed10.jsonl \\
        --checkpoint checkpoints/square-bc-human-v2 --yaw-min -0.39 --yaw-max 1.18 --out /tmp/turn.json

Each episode is replayed from its seed with the evaluation's sampler and noise stream (as
``episode_anatomy.py`` does), and the replay must match the file's outcome.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def wrist_turn(checkpoint: str, sampler: str, seed: int) -> dict:
    """One replayed episode: its nut yaw, the rule's and the other grasp, and the wrist's yaw path."""
    import torch

    from d3p_policy import load_checkpoint
    from d3p_sim import make_env, run_episode
    from d3p_training.evaluate import LocalPolicy
    from d3p_training.experts import Expert, ExpertConfig, SquareExpert, _wrap, _yaw_of

    torch.set_num_threads(1)
    policy = load_checkpoint(checkpoint)
    env = make_env(policy.spec.task)
    yaws: list[float] = []

    def on_action(t: int, obs: np.ndarray, action: np.ndarray, solved: bool) -> np.ndarray:
        measured = _yaw_of(Expert.eef(env)[1])
        yaws.append(measured if not yaws else yaws[-1] + _wrap(measured - yaws[-1]))
        return action

    ep = run_episode(env, LocalPolicy(policy, sampler, seed), seed=seed, on_action=on_action)
    env.reset(seed=seed)  # the start again, for the nut's yaw and the grasps
    raw = env.raw
    nut_yaw = _yaw_of(raw.sim.data.body_xmat[raw.obj_body_id[raw.nuts[0].name]].reshape(3, 3))
    env.close()
    expert = SquareExpert(ExpertConfig(style="human", grasp_yaw="current"))
    rule = expert._rule_grasp(nut_yaw, yaws[0])
    other = expert._other_grasp(rule)
    path = np.asarray(yaws)
    return {
        "seed": seed,
        "success": ep.success,
        "return": ep.total_return,
        "nut_yaw": nut_yaw,
        "start_yaw": float(path[0]),
        "rule_grasp": rule,
        "other_grasp": other if other != rule else None,
        "max_yaw": float(path.max()),
        "min_yaw": float(path.min()),
        "final_yaw": float(path[-1]),
        "past_rule": float(path.max() - rule) if rule >= path[0] else float(rule - path.min()),
        "steps_near_rule": int((np.abs(path - rule) < 0.15).sum()),
        "path_every_20": [round(float(y), 2) for y in path[::20]],
        "wrapped_pi": bool(path.max() > math.pi),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("episodes", type=Path, help="a Square evaluation's episodes-<sampler>.jsonl")
    ap.add_argument("--checkpoint", required=True, help="the checkpoint that evaluation ran")
    ap.add_argument("--yaw-min", type=float, default=-math.pi, help="replay starts with a nut yaw from here")
    ap.add_argument("--yaw-max", type=float, default=math.pi, help="... to here")
    ap.add_argument("--limit", type=int, default=10, help="the first N failures and N successes in the band")
    ap.add_argument("--out", type=Path, help="write the rows as JSON here")
    args = ap.parse_args()
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from square_yaw_breakdown import nut_yaws

    rows = [json.loads(line) for line in args.episodes.read_text().splitlines() if line.strip()]
    band = [r for r, y in zip(rows, nut_yaws([r["seed"] for r in rows]), strict=True) if args.yaw_min <= y < args.yaw_max]
    picked = [r for r in band if not r["success"]][: args.limit] + [r for r in band if r["success"]][: args.limit]
    out = []
    for r in picked:
        a = wrist_turn(args.checkpoint, r["sampler"], r["seed"])
        if (a["success"], a["return"]) != (r["success"], r["return"]):
            raise SystemExit(f"seed {r['seed']}: the replay ({a['success']}, {a['return']}) is not the evaluated episode's")
        out.append(a)
        print(
            f"seed {a['seed']} {'ok  ' if a['success'] else 'FAIL'} nut {a['nut_yaw']:+.2f} start {a['start_yaw']:+.2f} "
            f"rule {a['rule_grasp']:+.2f} other {a['other_grasp'] if a['other_grasp'] is None else round(a['other_grasp'], 2)} "
            f"range [{a['min_yaw']:+.2f}, {a['max_yaw']:+.2f}] final {a['final_yaw']:+.2f} near rule {a['steps_near_rule']}"
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"episodes_file": str(args.episodes), "checkpoint": args.checkpoint, "rows": out}, indent=1) + "\n")


if __name__ == "__main__":
    main()
