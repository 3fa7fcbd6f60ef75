"""Is there anything for the adaptor to learn on ``gate`` under the sampler RL trains with?

Probe of issue 35, item 1. ``gate_oracle.py`` measured the allocations with the inference sampler
(DDIM, η = 0: only the initial noise is random). RL rollouts sample every transition (η = 1, std
floored at 0.1), and the adaptor only ever sees outcomes under that sampler. This probe runs the
same allocations under both, batched over many episodes, and then measures the signal itself:
every chunk draws its step count at random from ``--random-ks``, and for each phase the success
of the episodes whose chunk in that phase took more steps is compared with those whose chunk took
fewer (a per-chunk Monte-Carlo advantage of the step count, the best a critic could estimate).

Finding, 2026-12-21 (gate-bc, 400 held-out episodes from seed 400000,
``results/rl/gate/probes/signal-bc-heldout.json``; about 20 s). Under the rollout sampler the
fixed-K frontier is flat from K = 2 to 10 (90.5%, 91.2%) and falls at K = 1 (45%). An adaptor
that starts at ten steps therefore sees no outcome that depends on its steps until it reaches
one. The steps matter at the start (the first chunk) and in the turn: two there and one
elsewhere give 92.2% (inference) and 93.8% (rollout) at NFE 1.31. Two in the turn alone give
88.2%, and ten everywhere 81.2%. The per-chunk signal is small. With each chunk drawing one or
two steps at random, a second step in one turn chunk raises the episode's success by 2.5 to 3
points (standard error 1.8). In the start chunk it raises it by 12 points (standard error 4.5).

    .venv/bin/python scripts/probes/gate_signal.py checkpoints/gate-bc --episodes 400 --seed 100000 \
        --out results/rl/gate/probes/signal-bc.json
    .venv/bin/python scripts/probes/gate_signal.py checkpoints/gate-bc --episodes 400 --seed 400000 \
        --out results/rl/gate/probes/signal-bc-heldout.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from d3p_policy import load_checkpoint
from d3p_policy.diffusion import NOISE_CLAMP
from d3p_policy.sampling import FixedSteps, initial_noise, transition_distribution
from d3p_sim import gate, make_env

SAMPLERS = {"inference": (0.0, 0.0), "rollout": (1.0, 0.1)}  # (η, std floor)


@torch.no_grad()
def sample(policy, obs: np.ndarray, ks: np.ndarray, eta: float, std_min: float, gen: torch.Generator) -> np.ndarray:
    """One chunk per row, row r denoised with ks[r] evenly spaced steps. (E, Tp, Da) actions."""
    sched = policy.schedule
    n = sched.num_levels
    nxt = {int(k): FixedSteps(sched, int(k))._next for k in np.unique(ks)}
    table = torch.stack([nxt.get(k, torch.zeros(n + 1, dtype=torch.int64)) for k in range(n + 1)])
    tables = (sched.level_timesteps(), sched.level_alpha_bars())
    on = policy.normalizer.normalize_obs(torch.as_tensor(obs, dtype=torch.float32))
    k_t = torch.as_tensor(ks, dtype=torch.int64)
    x = initial_noise(obs.shape[0], policy.spec.horizon_steps, policy.spec.action_dim, gen)
    level = torch.full((obs.shape[0],), n, dtype=torch.int64)
    while (level > 0).any():
        rows = torch.nonzero(level > 0).squeeze(-1)
        j = table[k_t[rows], level[rows]]
        mean, std = transition_distribution(policy.model, tables, on[rows], x[rows], level[rows], j, eta, std_min)
        noise = torch.randn(mean.shape, generator=gen).clamp(-NOISE_CLAMP, NOISE_CLAMP)
        x[rows] = mean + std[:, None, None] * noise
        level[rows] = j
    return policy.normalizer.unnormalize_action(x.clamp(-1, 1)).numpy()


def episodes(policy, choose, n: int, seed: int, sampler: str) -> dict:
    """``n`` episodes side by side; ``choose(obs (E, 4), phases, rng)`` gives each chunk's step count.
    Returns success (E,), return (E,), and per chunk: phase names (C, E) and step counts (C, E)."""
    eta, std_min = SAMPLERS[sampler]
    spec = policy.spec
    envs = [make_env(spec.task) for _ in range(n)]
    obs = np.stack([e.reset(seed + i) for i, e in enumerate(envs)])
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    ret, succ = np.zeros(n), np.zeros(n, bool)
    phases, ks = [], []
    from d3p_sim import get_task

    for _ in range(0, get_task(spec.task).horizon, spec.act_steps):
        ph = [gate.phase(o) for o in obs]
        k = choose(obs, ph, rng)
        actions = sample(policy, obs, k, eta, std_min, gen)
        for t in range(spec.act_steps):
            for i, e in enumerate(envs):
                o, r, s = e.step(actions[i, t])
                obs[i], ret[i], succ[i] = o, ret[i] + r, succ[i] | s
        phases.append(ph)
        ks.append(k)
    return {"success": succ, "return": ret, "phases": np.array(phases), "ks": np.array(ks)}


def allocation(steps: dict[str, int]):
    """Each chunk's step count from the phase it is asked for in (1 where ``steps`` names none)."""

    def choose(obs, ph, rng):
        return np.array([steps.get(p, 1) for p in ph])

    return choose


ROWS: list[tuple[str, dict[str, int]]] = [
    ("fixed:10", {p: 10 for p in gate.PHASES}),
    ("fixed:2", {p: 2 for p in gate.PHASES}),
    ("fixed:1", {}),
    ("2 in the turn", {"turn": 2}),
    ("2 at the start only", {"start": 2}),
    ("2 at the start and in the turn", {"start": 2, "turn": 2}),
    ("3 at the start and in the turn", {"start": 3, "turn": 3}),
    ("2 at the start, approach and turn", {"start": 2, "approach": 2, "turn": 2}),
    ("2 at the start, turn and exit", {"start": 2, "turn": 2, "exit": 2}),
    ("2 except 1 at the start and in the turn", {"approach": 2, "exit": 2, "goal": 2}),
]


def signal(res: dict, lo: int, hi: int) -> dict:
    """Per phase: success of episodes by the step count of one of their chunks in that phase,
    averaged over the phase's chunks, and its standard error."""
    out = {}
    succ = res["success"].astype(float)
    for p in gate.PHASES:
        diffs = []
        hi_s, lo_s = [], []
        for c in range(res["phases"].shape[0]):
            m = res["phases"][c] == p
            if m.sum() < 10:
                continue
            h = succ[m & (res["ks"][c] == hi)]
            lw = succ[m & (res["ks"][c] == lo)]
            if len(h) and len(lw):
                diffs.append(h.mean() - lw.mean())
                hi_s.append(h)
                lo_s.append(lw)
        if diffs:
            h, lw = np.concatenate(hi_s), np.concatenate(lo_s)
            se = float(np.sqrt(h.var() / len(h) + lw.var() / len(lw)))
            out[p] = {"chunks": len(diffs), "success_more_steps_minus_fewer": float(np.mean(diffs)), "pooled_se": se}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--random-ks", default="1,2", help="the two step counts a chunk draws from in the signal rows")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    policy = load_checkpoint(args.checkpoint)
    lo, hi = (int(k) for k in args.random_ks.split(","))
    result: dict = {"checkpoint": str(args.checkpoint), "episodes": args.episodes, "seed": args.seed, "rows": [], "signal": {}}
    for sampler in SAMPLERS:
        for name, steps in ROWS:
            t0 = time.time()
            r = episodes(policy, allocation(steps), args.episodes, args.seed, sampler)
            nfe = float(r["ks"].mean())
            row = {"sampler": sampler, "allocation": name, "success_rate": float(r["success"].mean()), "nfe_mean": nfe}
            row["wall_s"] = round(time.time() - t0, 1)
            result["rows"].append(row)
            print(f"{sampler:>9} {name:>40}: success {row['success_rate']:.1%} NFE {nfe:.2f} ({row['wall_s']} s)", flush=True)
        r = episodes(policy, lambda obs, ph, rng: rng.choice([lo, hi], size=len(ph)), args.episodes, args.seed, sampler)
        result["signal"][sampler] = {"success_rate": float(r["success"].mean()), "by_phase": signal(r, lo, hi)}
        print(sampler, "random", lo, hi, json.dumps(result["signal"][sampler], indent=1), flush=True)
    result["command"] = (
        f"scripts/probes/gate_signal.py {args.checkpoint} --episodes {args.episodes} --seed {args.seed} --random-ks {args.random_ks}"
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
