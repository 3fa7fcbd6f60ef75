"""Where a BC policy's episodes go: for each episode of an evaluation, the phase it ended in, the
steps it spent in each phase, and the share of steps whose commanded motion is still (a pause as
people make them, imitated), replayed from the committed episode file's seeds.

Probe of 2026-12-21 (issue 35, item 2): human-style demonstrations pause at phase changes and move
at 0.5-1x the scripted speed; this tells whether their BC policy fails by stalling (long still
stretches, out of time at the horizon) or somewhere else (never grasping, never reaching the peg).

    .venv/bin/python scripts/probes/episode_anatomy.py results/bc/square-human/episodes-fixed10.jsonl \\
        --checkpoint checkpoints/square-bc-human --limit 40 --out /tmp/anatomy.json

The replay uses the evaluation's own seeds, sampler and noise stream (``evaluate.LocalPolicy``
seeded with the episode's seed), so each replayed episode is the one ``evaluate`` runs now; the
probe stops, naming the seed, if a replay's success or return differs from the file's (a file
written by an older version of the sampling code can differ by a step).

With ``--horizon H`` (longer than the task's) the same episodes run on to step H, and each row
also says when, if ever, the episode first succeeds: a failure that succeeds after the task's
horizon was slow, one that never does is stuck. Rows then compare with the file's up to the task's
horizon only (the first success step, if it came before it).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

STILL = 0.05  # |commanded translation| below this (action units, 1 = 5 cm) counts as still


def anatomy(checkpoint: str, sampler: str, seed: int, horizon: int | None = None) -> dict:
    """One evaluated episode, replayed: its phases, still steps and outcome."""
    import torch

    from d3p_policy import load_checkpoint
    from d3p_sim import make_env, run_episode
    from d3p_training.evaluate import LocalPolicy
    from d3p_training.trace import phase_tracker

    torch.set_num_threads(1)
    policy = load_checkpoint(checkpoint)
    env = make_env(policy.spec.task)
    phase = phase_tracker(env)
    motion: list[float] = []

    def on_action(t: int, obs: np.ndarray, action: np.ndarray, solved: bool) -> np.ndarray:
        motion.append(float(np.abs(action[:3]).max()))
        return action

    ep = run_episode(
        env,
        LocalPolicy(policy, sampler, seed),
        seed=seed,
        horizon=horizon,
        on_chunk=lambda t, obs, solved: {"phase": phase(obs, solved)},
        on_action=on_action,
    )
    env.close()
    steps = Counter()
    for a, b in zip(ep.chunks, [*ep.chunks[1:], None]):
        steps[a["phase"]] += (b["t"] if b else len(motion)) - a["t"]
    still = np.asarray(motion) < STILL
    return {
        "seed": seed,
        "success": ep.success,
        "return": ep.total_return,
        "first_success_step": ep.first_success_step,
        "last_phase": ep.chunks[-1]["phase"],
        "steps_by_phase": dict(steps),
        "still_share": float(still.mean()),
        "longest_still": int(max((len(r) for r in "".join("1" if s else "0" for s in still).split("0")), default=0)),
    }


def _task_horizon(checkpoint: str) -> int:
    from d3p_policy import load_checkpoint
    from d3p_sim import TASKS

    return TASKS[load_checkpoint(checkpoint).spec.task].horizon


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("episodes", type=Path, help="an evaluation's episodes-<sampler>.jsonl")
    ap.add_argument("--checkpoint", required=True, help="the checkpoint that evaluation ran")
    ap.add_argument("--limit", type=int, default=40, help="episodes to replay: the first N failures and as many successes")
    ap.add_argument("--horizon", type=int, help="run each episode on to this step (default: the task's horizon)")
    ap.add_argument("--out", type=Path, help="write the per-episode rows and the summary as JSON here")
    args = ap.parse_args()
    rows = [json.loads(line) for line in args.episodes.read_text().splitlines() if line.strip()]
    picked = [r for r in rows if not r["success"]][: args.limit] + [r for r in rows if r["success"]][: args.limit]
    out = []
    for r in picked:
        a = anatomy(args.checkpoint, r["sampler"], r["seed"], args.horizon)
        if args.horizon:  # the file's episode is this one's first task-horizon steps
            first = a["first_success_step"]
            a["success_within_horizon"] = first is not None and first < _task_horizon(args.checkpoint)
            if a["success_within_horizon"] != r["success"] or (r["success"] and first != r["first_success_step"]):
                raise SystemExit(
                    f"seed {r['seed']}: the replay's first success ({first}) is not the evaluated episode's ({r['first_success_step']})"
                )
        elif (a["success"], a["return"]) != (r["success"], r["return"]):
            raise SystemExit(
                f"seed {r['seed']}: the replay ({a['success']}, {a['return']}) is not the evaluated episode ({r['success']}, {r['return']})"
            )
        out.append(a)
    summary: dict = {}
    ok_key = "success_within_horizon" if args.horizon else "success"
    for ok in (False, True):
        group = [a for a in out if a[ok_key] is ok]
        if not group:
            continue
        phases = sorted({p for a in group for p in a["steps_by_phase"]})
        summary["successes" if ok else "failures"] = {
            "episodes": len(group),
            "last_phase": dict(Counter(a["last_phase"] for a in group)),
            "mean_steps_by_phase": {p: float(np.mean([a["steps_by_phase"].get(p, 0) for a in group])) for p in phases},
            "still_share_mean": float(np.mean([a["still_share"] for a in group])),
            "longest_still_median": float(np.median([a["longest_still"] for a in group])),
        }
        if args.horizon and not ok:
            late = sorted(a["first_success_step"] for a in group if a["first_success_step"] is not None)
            summary["failures"]["succeed_by_horizon"] = {"horizon": args.horizon, "episodes": len(late), "first_success_steps": late}
    print(json.dumps(summary, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps({"episodes_file": str(args.episodes), "checkpoint": args.checkpoint, "summary": summary, "rows": out}, indent=1)
            + "\n"
        )


if __name__ == "__main__":
    main()
