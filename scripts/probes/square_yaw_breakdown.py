"""Success of a Square evaluation by the nut's initial yaw, and where the expert's grasp jumps.

Probe of 2026-12-15. Finding: 13 of square-bc-dppo-size's 14 failures at K = 10 start within
0.85 rad of the two nut yaws where the expert's choice between its two grasps jumps (+1.50 and
-1.64 rad); success is 100% in most bins away from them (docs/results-notes.md).

    .venv/bin/python scripts/probes/square_yaw_breakdown.py results/bc/square-dppo-size/episodes-fixed10.jsonl

Each episode's initial state is rebuilt from its seed (a reset, no policy), so any committed
``episodes-*.jsonl`` of a Square evaluation can be broken down. The expert takes, of the two grasps
pi apart, the one chosen by ``ExpertConfig.grasp_yaw``; the nut yaws where that choice jumps from one
grasp to the other are printed too, since a policy trained on its demonstrations sees two targets
there. With ``--nfe`` it also prints, per bin, the mean NFE of the chunks from each episode's first
success on (the hold on the peg), how many of those holds cost more than 7 NFE, and the share of
the steps after the first success that are still successes (the reward is 1 per successful step and
episodes run to the horizon, so that share is return / (horizon - first success step)).
With ``--two-grasps`` it also splits the episodes by whether style "human"'s expert could take
either of the two grasps pi apart from that start (where ``_other_grasp`` fits, its demonstrations
hold both, drawn per episode) or only the rule's: the choice the observation does not reveal.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from d3p_sim import TASKS, TaskEnv
from d3p_training.experts import GRASP_YAW_CHOICES, ExpertConfig, SquareExpert, _yaw_of


def nut_yaws(seeds: list[int]) -> list[float]:
    env = TaskEnv("square")
    out = []
    for seed in seeds:
        env.reset(seed=seed)
        raw = env.raw
        bid = raw.obj_body_id[raw.nuts[0].name]
        out.append(_yaw_of(raw.sim.data.body_xmat[bid].reshape(3, 3)))
    env.close()
    return out


def grasp_jumps(grasp_yaw: str, gripper_yaw: float = 1.55, n: int = 3601) -> list[float]:
    """Nut yaws where the chosen grasp yaw jumps, for a wrist at ``gripper_yaw`` (home: about 1.55)."""
    expert = SquareExpert(ExpertConfig(grasp_yaw=grasp_yaw))
    grid = np.linspace(-math.pi, math.pi, n)
    g = np.array([expert._grasp_yaw(float(y), gripper_yaw) for y in grid])
    return [float((grid[i] + grid[i + 1]) / 2) for i in np.flatnonzero(np.abs(np.diff(g)) > 1.0)]


def both_grasps_fit(yaws: list[float], gripper_yaw: float = 1.55) -> np.ndarray:
    """Per nut yaw, whether style "human" (``grasp_yaw="current"``) may take either grasp there."""
    expert = SquareExpert(ExpertConfig(style="human", grasp_yaw="current"))
    rules = [expert._rule_grasp(y, gripper_yaw) for y in yaws]
    return np.array([expert._other_grasp(r) != r for r in rules])


def hold_nfe(row: dict, act_steps: int = TASKS["square"].act_steps) -> float:
    """Mean NFE of an episode's chunks from the one holding its first successful step on."""
    return float(np.mean(row["nfe"][row["first_success_step"] // act_steps :]))


def hold_kept(row: dict, horizon: int = TASKS["square"].horizon) -> float:
    """Share of an episode's steps from its first success to the horizon that are successes."""
    return float(row["return"] / (horizon - row["first_success_step"]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("episodes", type=Path, help="an episodes-*.jsonl of a Square evaluation")
    p.add_argument("--bins", type=int, default=16, help="yaw bins over [-pi, pi) (default 16)")
    p.add_argument("--grasp-yaw", choices=GRASP_YAW_CHOICES, default="home", help="the expert's grasp rule (default home)")
    p.add_argument("--nfe", action="store_true", help="also the NFE after the first success, per bin")
    p.add_argument("--two-grasps", action="store_true", help="also success where style human's data holds both grasps")
    args = p.parse_args()
    rows = [json.loads(line) for line in args.episodes.read_text().splitlines() if line.strip()]
    yaws = nut_yaws([r["seed"] for r in rows])
    ok = np.array([bool(r["success"]) for r in rows])
    edges = np.linspace(-math.pi, math.pi, args.bins + 1)
    idx = np.clip(np.digitize(yaws, edges) - 1, 0, args.bins - 1)
    print(f"{args.episodes}: {ok.sum()}/{len(ok)} successes")
    for b in range(args.bins):
        m = idx == b
        rate = f"{ok[m].mean():.0%}" if m.any() else "—"
        line = f"  nut yaw [{edges[b]:+.2f}, {edges[b + 1]:+.2f}): {int(m.sum()):3d} episodes, success {rate}"
        if args.nfe:
            held = [r for r, inside in zip(rows, m, strict=True) if inside and r.get("first_success_step") is not None]
            holds, kept = [hold_nfe(r) for r in held], [hold_kept(r) for r in held]
            if held:
                line += f", NFE after success {np.mean(holds):.2f}, {sum(h > 7 for h in holds)}/{len(holds)} above 7"
                line += f", successful steps after it {np.mean(kept):.1%} (lowest {min(kept):.1%})"
        print(line)
    print("  failed at nut yaws:", " ".join(f"{y:+.2f}" for y, s in sorted(zip(yaws, ok, strict=True)) if not s))
    if args.two_grasps:
        both = both_grasps_fit(yaws)
        for name, m in (("both grasps in the data", both), ("the rule's grasp only", ~both)):
            rate = f"{ok[m].mean():.0%}" if m.any() else "—"
            print(f"  {name}: {int(m.sum())} episodes, success {rate}")
    print(
        f"  the expert's grasp jumps ({args.grasp_yaw} rule, wrist at home) at nut yaws:",
        " ".join(f"{y:+.2f}" for y in grasp_jumps(args.grasp_yaw)),
    )


if __name__ == "__main__":
    main()
