"""Success of a policy under the RL rollout's stochastic chains, against its deterministic DDIM chain.

Probe of 2026-12-25 (issue 35, item 3). The Square human-v3 D3P run's rollouts fell from 85% (stage
1, K = 10) to 3% success in the first stage-2 iterations, at 1.5 NFE, though the same BC policy
succeeds 87% of the time with 2 deterministic steps. An RL rollout samples every transition: DDIM
with eta (``RLConfig.eta``, 1 by default) and a floor ``std_min`` (0.1) on its std, so the first
suspect was that noise at long strides. This probe runs the same episodes under each (K, eta,
std_min) asked for, the chains sampled as ``rollout.sample_chains`` samples them, and prints the
success and return of each. What it found (docs/results-notes.md, "Square on human-style data
under the protocol"): the noise costs nothing at K = 2; it was stage 1's DPPO at K = 10 that left
the one-step chain at 0%.

    .venv/bin/python scripts/probes/rollout_noise.py --checkpoint checkpoints/square-bc-human-v3 \\
        --chain 10:1.0:0.1 --chain 2:1.0:0.1 --chain 2:0.0:0 --episodes 16 --out /tmp/noise.json

``K:ETA:STD_MIN``; eta 0 with std_min 0 is the deterministic chain. Seeds default to the tuning
range (110000+), not the seeds results are reported on.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def parse_chain(text: str) -> tuple[int, float, float]:
    try:
        k, eta, std_min = text.split(":")
        out = int(k), float(eta), float(std_min)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--chain {text!r}: expected K:ETA:STD_MIN, e.g. 2:1.0:0.1") from None
    if not 1 <= out[0] <= 10 or out[1] < 0 or out[2] < 0:
        raise argparse.ArgumentTypeError(f"--chain {text!r}: need 1 <= K <= 10, eta >= 0 and std_min >= 0")
    return out


def chain_actions(policy, obs, k: int, eta: float, std_min: float, generator):
    """Action chunks (B, Tp, Da) in env units for raw observations (B, obs_dim), from a K-step chain
    whose every transition is sampled as ``rollout.sample_chains`` samples it: DDIM with ``eta`` and
    the std floored at ``std_min`` (eta 0: the deterministic chain ``policy.sample`` runs)."""
    import torch

    from d3p_policy import FixedSteps
    from d3p_policy.diffusion import NOISE_CLAMP
    from d3p_policy.sampling import initial_noise, run_chain, transition_distribution

    sched, spec = policy.schedule, policy.spec
    tables = (sched.level_timesteps(), sched.level_alpha_bars())
    rule = FixedSteps(sched, k)
    obs_n = policy.normalizer.normalize_obs(torch.as_tensor(obs, dtype=torch.float32))

    def step(rows, xa, la, done):
        j = rule(obs_n[rows], xa, la)
        mean, std = transition_distribution(policy.model, tables, obs_n[rows], xa, la, j, eta, std_min)
        noise = torch.randn(xa.shape, generator=generator).clamp(-NOISE_CLAMP, NOISE_CLAMP)
        return mean + std[:, None, None] * noise, j

    with torch.no_grad():
        x = initial_noise(obs_n.shape[0], spec.horizon_steps, spec.action_dim, generator)
        chain = run_chain(x, sched.num_levels, step, record_levels=False)
    return policy.normalizer.unnormalize_action(chain.actions.clamp(-1, 1)).numpy(), chain.nfe


def episode(checkpoint: str, seed: int, k: int, eta: float, std_min: float, horizon: int | None = None) -> dict:
    import torch

    from d3p_policy import load_checkpoint
    from d3p_sim import Chunk, TaskEnv, run_episode

    torch.set_num_threads(1)
    policy = load_checkpoint(checkpoint)
    gen = torch.Generator().manual_seed(seed)

    def act(obs):
        actions, nfe = chain_actions(policy, obs[None], k, eta, std_min, gen)
        return Chunk(actions=actions[0, : policy.spec.act_steps], nfe=int(nfe[0]))

    env = TaskEnv(policy.spec.task)
    try:
        ep = run_episode(env, act, seed=seed, horizon=horizon)
    finally:
        env.close()
    return {"seed": seed, "k": k, "eta": eta, "std_min": std_min, "success": ep.success, "return": ep.total_return}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--chain", type=parse_chain, action="append", required=True, help="K:ETA:STD_MIN (repeat)")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=110_000, help="first episode seed (tuning range)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    t0 = time.time()
    jobs = [(a.checkpoint, a.seed + i, *c) for c in a.chain for i in range(a.episodes)]
    with ProcessPoolExecutor(a.workers) as pool:
        rows = list(pool.map(episode, *zip(*jobs, strict=True)))
    summary = []
    for k, eta, std_min in a.chain:
        mine = [r for r in rows if (r["k"], r["eta"], r["std_min"]) == (k, eta, std_min)]
        succ = sum(r["success"] for r in mine) / len(mine)
        ret = sum(r["return"] for r in mine) / len(mine)
        summary.append({"k": k, "eta": eta, "std_min": std_min, "episodes": len(mine), "success_rate": succ, "return_mean": ret})
        print(f"K={k} eta={eta} std_min={std_min}: success {succ:.0%}, return {ret:.1f} ({len(mine)} episodes)", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(
        json.dumps({"checkpoint": a.checkpoint, "summary": summary, "episodes": rows, "wall_s": round(time.time() - t0, 1)}, indent=1)
        + "\n"
    )
    print(f"wrote {a.out} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
