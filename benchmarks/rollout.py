"""Rollout throughput: environment steps per second per core, and where an RL iteration's time goes.

    .venv/bin/python benchmarks/rollout.py --task square --out results/rl/rollout_throughput.json

For one task it measures, on an otherwise idle machine:
1. one robosuite env stepped in this process (policy-like actions: a slow sinusoid), steps/s on one core;
2. ``--envs`` envs over 1, 2, … (``--workers``) workers, multiprocessing (``VecEnv``) and Ray
   actors (``RayVecEnv``, a local Ray started for the measurement), stepped a whole chunk (Ta = 4
   actions) at a time as the trainer does: env steps/s for the machine (the variants alternate
   within each run, so the machine's drift hits them alike);
3. the learner's share: a stochastic 10-step chain for ``--envs`` observations (``sample_chains``),
   ms per chunk step, against the env time of the same chunk step;
4. the split of committed runs' iterations into rollout and update time, from their ``log.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent


def env_steps_per_s(task: str, steps: int) -> float:
    from d3p_sim import make_env

    env = make_env(task)
    env.reset(seed=0)
    t = np.arange(steps)[:, None] * 0.05
    actions = 0.3 * np.sin(t + np.arange(7)[None, :])
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def vecenv_steps_per_s(task: str, envs: int, workers: int, chunks: int, backend: str = "processes") -> float:
    from d3p_training.rl.ray_envs import RayVecEnv
    from d3p_training.rl.vecenv import VecEnv

    rng = np.random.default_rng(0)
    with VecEnv(task, envs, workers) if backend == "processes" else RayVecEnv(task, envs, workers) as vec:
        vec.reset(np.arange(envs))
        vec.step(rng.uniform(-0.3, 0.3, size=(envs, 4, 7)))  # warm
        t0 = time.perf_counter()
        for _ in range(chunks):
            vec.step(rng.uniform(-0.3, 0.3, size=(envs, 4, 7)))
        dt = time.perf_counter() - t0
    return envs * 4 * chunks / dt


def chain_ms(checkpoint: Path, envs: int, repeats: int) -> float:
    from d3p_policy import FixedSteps, load_checkpoint
    from d3p_training.rl.config import RLConfig
    from d3p_training.rl.rollout import sample_chains

    policy = load_checkpoint(checkpoint)
    cfg = RLConfig(task=policy.spec.task)
    sched = policy.schedule
    tables = (sched.level_timesteps(), sched.level_alpha_bars())
    fixed = FixedSteps(sched, 10)
    gen = torch.Generator().manual_seed(0)
    obs = torch.zeros(envs, policy.spec.obs_dim)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sample_chains(policy, tables, obs, cfg, gen, None, fixed)
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times[1:])


def committed_split() -> list[dict]:
    rows = []
    for log in sorted((ROOT / "checkpoints").glob("*/log.csv")):
        it = list(csv.DictReader(log.open()))
        if not it or "rollout_s" not in it[0]:
            continue
        ro = statistics.median(float(r["rollout_s"]) for r in it)
        up = statistics.median(float(r["update_s"]) for r in it)
        # Logs before the chunk_steps column named the chunk steps env_steps.
        chunk_steps = int(it[0].get("chunk_steps") or it[0]["env_steps"] or 0)
        rows.append({"run": log.parent.name, "iterations": len(it), "rollout_s_median": ro, "update_s_median": up,
                     "rollout_share": ro / (ro + up), "chunk_steps_per_iteration": chunk_steps})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="square")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--workers", type=int, action="append", default=None, help="worker counts to measure (default 1 .. cores)")
    ap.add_argument("--steps", type=int, default=600, help="single-env steps")
    ap.add_argument("--chunks", type=int, default=25, help="chunk steps per VecEnv measurement")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    single = [env_steps_per_s(args.task, args.steps) for _ in range(min(args.runs, 3))]
    print(
        f"{args.task}: one env, one core: {statistics.median(single):.0f} steps/s (runs {', '.join(f'{x:.0f}' for x in single)})",
        flush=True,
    )
    vec: dict[str, list[float]] = {}
    for _ in range(args.runs):  # alternating, so the machine's drift hits every variant alike
        for w in args.workers or range(1, (os.cpu_count() or 2) + 1):
            for backend in ("processes", "ray"):
                vec.setdefault(f"{w} workers ({backend})", []).append(vecenv_steps_per_s(args.task, args.envs, w, args.chunks, backend))
    pairs = {}
    for w in args.workers or range(1, (os.cpu_count() or 2) + 1):
        ratios = [r / p for r, p in zip(vec[f"{w} workers (ray)"], vec[f"{w} workers (processes)"])]
        pairs[str(w)] = {"median": statistics.median(ratios), "per_run": ratios}
        print(f"  {w} workers: Ray / processes = {statistics.median(ratios):.2f} (per run {', '.join(f'{x:.2f}' for x in ratios)})")
    for name, v in vec.items():
        print(
            f"  VecEnv {args.envs} envs, {name}: {statistics.median(v):.0f} env steps/s (runs {', '.join(f'{x:.0f}' for x in v)})",
            flush=True,
        )
    ckpt = ROOT / "checkpoints" / f"{args.task}-bc"
    chain = chain_ms(ckpt, args.envs, 7) if ckpt.is_dir() else None
    best = max(statistics.median(v) for v in vec.values())
    env_ms = 1000 * args.envs * 4 / best
    if chain is not None:
        print(f"  learner: a 10-step chain for {args.envs} envs {chain:.1f} ms per chunk step; the envs' chunk step {env_ms:.0f} ms")
    split = committed_split()
    for r in split:
        print(
            f"  {r['run']}: rollout {r['rollout_s_median']:.1f} s, update {r['update_s_median']:.1f} s per iteration ({r['rollout_share']:.0%} rollout)"
        )
    if args.out:
        doc = {
            "meta": {"command": " ".join(["python", *sys.argv]), "cpus": os.cpu_count(), "torch_threads": 1},
            "task": args.task,
            "single_env_steps_per_s": single,
            "vecenv_env_steps_per_s": vec,
            "ray_over_processes": pairs,
            "envs": args.envs,
            "chain_ms_per_chunk_step": chain,
            "env_ms_per_chunk_step": env_ms,
            "committed_iterations": split,
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
