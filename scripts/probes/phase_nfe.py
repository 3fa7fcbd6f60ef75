"""NFE before and after an episode's first success, as the trainer's rollouts sample and as the
evaluation does: does the adaptor spend extra steps after the first success on the states it was
trained on, or only on the ones the evaluated sampler reaches?

Probe of 2026-12-17. Finding: on can-d3p-s1 the hold's advantages are about five times noisier
than those before the success (mean |A| 0.055 before, 0.282 in the hold under the rollout sampler),
while eq. 5 pays about the same for one step fewer in both, so the adaptor keeps the hold's steps
against a clear but noisy signal (docs/results-notes.md). It reads the run's critic from its resume
state, which a finished run drops from the tree (docs/design.md, "What the repository keeps"):
where it is gone, rerun the run first or read it from an earlier commit.

The evaluated D3P sampler runs the base with eta = 0 and the adaptor's mean stride; a training
rollout runs it with eta = 1 (std floored at ``std_min``) and a stride drawn from the adaptor's
Gaussian. This plays the same episode seeds with the rollout's own code (``rl.rollout.collect``)
under the four combinations of (eta, stride) and reports, per combination, the mean NFE of the
chunks before the first success and of those from it on (the "hold"), with the success rate.
For each phase it also gives the env advantage the trainer would compute on that rollout (GAE with
the run's own critic, gamma, lambda and reward scale) and what eq. 5 pays for one denoising step
fewer at that advantage: the push the adaptor's reward gives toward fewer steps there. A run's
final state comes from its committed resume state.

    .venv/bin/python scripts/probes/phase_nfe.py checkpoints/can-d3p-s1 --episodes 12 --out results/rl/can/d3p-s1/phase-nfe.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

COMBOS = {  # name: (eta, std_min, stride drawn from the adaptor's Gaussian)
    "rollout (eta 1, drawn stride)": (1.0, None, True),
    "eta 1, mean stride": (1.0, None, False),
    "eta 0, drawn stride": (1e-6, 1e-8, True),  # eta 0 up to a std of 1e-8 (the rollout records a likelihood)
    "evaluated (eta 0, mean stride)": (1e-6, 1e-8, False),
}


def phases(success: np.ndarray, values: np.ndarray, chunks: int) -> dict[str, list[float]]:
    """Per-episode means of ``values`` over the chunks before the first successful chunk and over
    those from it on, from (S, E) arrays holding whole episodes of ``chunks`` chunk steps each, one
    after another; episodes solved in their first chunk or never count only in "success"."""
    out: dict[str, list[float]] = {"before": [], "hold": [], "success": []}
    for start in range(0, success.shape[0], chunks):
        s, v = success[start : start + chunks], values[start : start + chunks]
        for e in range(s.shape[1]):
            hit = np.flatnonzero(s[:, e])
            out["success"].append(float(len(hit) > 0))
            if len(hit) and 0 < hit[0] < chunks:
                out["before"].append(float(v[: hit[0], e].mean()))
                out["hold"].append(float(v[hit[0] :, e].mean()))
    return out


def env_advantage(ro, critic, scale: float, cfg) -> np.ndarray:
    """Â per (chunk step, env) as the trainer's update computes it (fixed reward scale: the run's
    last running one)."""
    from d3p_training.rl.ppo import rollout_gae
    from d3p_training.rl.trainer import rollout_values

    values, last = rollout_values(critic, ro)
    return rollout_gae(ro.rewards * scale, values, last, ro.dones, cfg.gamma_env, cfg.gae_lambda, cfg.bootstrap_at_horizon)[0]


def main() -> None:
    import torch

    from d3p_policy import load_checkpoint
    from d3p_training.resume import load_state
    from d3p_training.rl.config import RLConfig
    from d3p_training.rl.critics import AdaptorCritic
    from d3p_training.rl.ppo import adaptor_reward
    from d3p_training.rl.rollout import collect, episode_chunk_steps
    from d3p_training.rl.vecenv import VecEnv

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a D3P run's folder (with its resume state)")
    p.add_argument("--episodes", type=int, default=12, help="episodes per combination (even: two envs)")
    p.add_argument("--seed-base", type=int, default=100_000, help="the first episode seed")
    p.add_argument("--combo", action="append", choices=list(COMBOS), help="only these combinations (default: all four)")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    if a.episodes < 2 or a.episodes % 2:
        p.error(f"--episodes must be an even number of at least 2, got {a.episodes}")
    state = load_state(Path(a.checkpoint))
    if state is None:
        p.error(f"{a.checkpoint} has no resume state (resume.json): its adaptor critic is needed")
    cfg = RLConfig.from_dict(state["config"])
    if cfg.mode != "d3p":
        p.error(f"{a.checkpoint} is a {cfg.mode} run; this compares the adaptor's strides")
    base = dataclasses.replace(cfg, n_envs=2, env_workers=2, episodes_per_iteration=a.episodes // 2, env_seed_base=a.seed_base)
    policy = load_checkpoint(a.checkpoint)  # the run's last weights: base and adaptor
    adaptor = policy.adaptor
    assert adaptor is not None
    spec = policy.spec
    critic = AdaptorCritic(spec.obs_dim, spec.horizon_steps, spec.action_dim, policy.schedule.num_levels, cfg.adaptor_critic_hidden)
    critic.load_state_dict(state["adaptor_critic"])  # only recorded by the rollout, never trained here
    from hold_probe import run_critic  # scripts/ is on the path when this runs as a script

    _, env_critic, scale = run_critic(a.checkpoint, spec.obs_dim)  # the env critic and its last reward scale
    log_std = adaptor.log_std.detach().clone()
    chunks = len(episode_chunk_steps(base.horizon, base.task, spec.act_steps))
    vec = VecEnv(base.task, base.n_envs, base.env_workers)
    results = {}
    try:
        for name in a.combo or list(COMBOS):
            eta, std_min, drawn = COMBOS[name]
            run_cfg = dataclasses.replace(base, eta=eta, std_min=cfg.std_min if std_min is None else std_min)
            with torch.no_grad():
                adaptor.log_std.copy_(log_std if drawn else torch.tensor(-30.0))
            gen = torch.Generator().manual_seed(cfg.seed)
            ro = collect(vec, policy, run_cfg, 0, True, critic.eval(), gen)
            adv = env_advantage(ro, env_critic, scale, cfg)
            succ = ro.episode_success.astype(float)
            gain = adaptor_reward(adv, succ, ro.nfe - 1, cfg.alpha, cfg.beta, cfg.gamma_s)
            gain -= adaptor_reward(adv, succ, ro.nfe, cfg.alpha, cfg.beta, cfg.gamma_s)
            per = {"nfe": ro.nfe.astype(float), "env_adv_abs": np.abs(adv), "eq5_gain_one_step_fewer": gain}
            ph = {k: phases(ro.success, v, chunks) for k, v in per.items()}
            results[name] = {"success_rate": float(np.mean(ph["nfe"]["success"])), "nfe_mean": float(ro.nfe.mean())}
            for k, v in ph.items():
                for part in ("before", "hold"):
                    results[name][f"{k}_{part}"] = float(np.mean(v[part])) if v[part] else None
            results[name]["episodes_with_both"] = len(ph["nfe"]["before"])
            print(f"{name:32s} {json.dumps(results[name])}", flush=True)
    finally:
        vec.close()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    seeds = f"{a.seed_base}-{a.seed_base + a.episodes - 1}"
    out.write_text(
        json.dumps({"checkpoint": a.checkpoint, "seeds": seeds, "adaptor_std": float(log_std.exp()), "combos": results}, indent=2)
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
