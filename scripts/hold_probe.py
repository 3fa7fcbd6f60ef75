"""What the adaptor reads when it spends more steps after an episode's first success.

For each seed: one episode with the D3P sampler (as evaluated: eta = 0, the adaptor's mean stride),
keeping the observation of every chunk. The chunks from the first success on (the "hold") are then
sampled again, each with its own fixed noise: as observed, and with one part of the observation
(one robosuite key of d3p_sim's flat observation) set back to its value in the last chunk before
the success. A group whose reset brings the hold's NFE back down is what the adaptor
reads there. Episodes without a success are skipped.

    .venv/bin/python scripts/hold_probe.py checkpoints/can-d3p-s0 --seeds 100000-100005 --out results/rl/can/d3p-s0/hold-probe.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

# The flat observation per task as robosuite's keys, in d3p_sim's order (robomimic's low-dim order:
# the object state, then eef pos, eef quat, gripper). Each key is one group the probe resets.
_ROBOT = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
PARTS = {
    "lift": ("cube_pos", "cube_quat", "gripper_to_cube_pos", *_ROBOT),
    "can": ("Can_to_robot0_eef_pos", "Can_to_robot0_eef_quat", "Can_pos", "Can_quat", *_ROBOT),
    "square": ("SquareNut_to_robot0_eef_pos", "SquareNut_to_robot0_eef_quat", "SquareNut_pos", "SquareNut_quat", *_ROBOT),
}


def groups(task: str, obs_dict: dict[str, np.ndarray]) -> dict[str, tuple[int, int]]:
    """Each part's slice of the flat observation, from the widths in a raw observation dict."""
    out, at = {}, 0
    for key in PARTS[task]:
        width = int(np.asarray(obs_dict[key]).size)
        out[key] = (at, at + width)
        at += width
    return out


def probe(checkpoint: str, seed: int) -> dict | None:
    import torch

    from d3p_policy import load_checkpoint
    from d3p_sim import TaskEnv, run_episode
    from d3p_training.evaluate import LocalPolicy

    policy = load_checkpoint(checkpoint)
    env = TaskEnv(policy.spec.task)
    seen: list[np.ndarray] = []
    step_rewards: list[float] = []
    env_step = env.step

    def step(action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        out = env_step(action)
        step_rewards.append(out[1])
        return out

    env.step = step  # type: ignore[method-assign]
    ep = run_episode(env, LocalPolicy(policy, "d3p", seed), seed=seed, on_chunk=lambda t, o, s: (seen.append(o.copy()), {})[1])
    parts = groups(policy.spec.task, env.obs_dict)
    env.close()
    if ep.first_success_step is None:
        return None
    t = np.array([c["t"] for c in ep.chunks])
    obs = np.stack(seen)
    pre, hold = np.flatnonzero(t < ep.first_success_step), np.flatnonzero(t >= ep.first_success_step)
    ref = pre[-1]

    def nfe(rows: np.ndarray) -> float:
        out = []
        for i, o in zip(hold, rows):
            _, chain = policy.sample(o[None], "d3p", generator=torch.Generator().manual_seed(10_000 + int(i)))
            out.append(int(chain.nfe[0]))
        return float(np.mean(out))

    reset = {}
    for name, (a, b) in parts.items():
        rows = obs[hold].copy()
        rows[:, a:b] = obs[ref, a:b]
        reset[name] = nfe(rows)
    # The chunk rewards, and the step at which each chunk starts, as the trainer's rollout sees them.
    edges = [*t.tolist(), len(step_rewards)]
    chunk_rewards = np.array([sum(step_rewards[a:b]) for a, b in zip(edges[:-1], edges[1:])])
    return {
        "seed": seed,
        "signals": training_signals(checkpoint, policy, obs, chunk_rewards, np.array([c["nfe"] for c in ep.chunks]), pre, hold),
        "first_success_step": ep.first_success_step,
        "nfe_before": float(np.mean([ep.chunks[i]["nfe"] for i in pre])),
        "nfe_hold": float(np.mean([ep.chunks[i]["nfe"] for i in hold])),
        "nfe_hold_replayed": nfe(obs[hold]),
        "nfe_hold_with_group_reset": reset,
        "nfe_hold_with_all_reset": nfe(np.repeat(obs[ref][None], len(hold), 0)),
        # how far each group moves over the hold: raw units, last hold chunk against the last chunk before it
        "group_change": {name: np.round(obs[hold[-1], a:b] - obs[ref, a:b], 4).tolist() for name, (a, b) in parts.items()},
    }


def training_signals(checkpoint: str, policy, obs, chunk_rewards, nfe, pre, hold) -> dict | None:
    """What the run's own critic and eq. 5 make of this episode, had it been a rollout: the env
    advantage Â (GAE over chunks with the run's γ, λ, reward scale and terminal horizon) and the
    adaptor's chain reward, before the success and by fifth of the hold. From the run's resume
    state; None for a run committed without one."""
    import torch

    from d3p_training.resume import load_state
    from d3p_training.rl.config import RLConfig
    from d3p_training.rl.critics import ObsCritic
    from d3p_training.rl.ppo import adaptor_reward, gae

    state = load_state(Path(checkpoint))
    if state is None:
        return None
    cfg = RLConfig.from_dict(state["config"])
    critic = ObsCritic(obs.shape[1], cfg.critic_hidden)
    critic.load_state_dict(state["critic"])
    with torch.no_grad():
        on = policy.normalizer.normalize_obs(torch.as_tensor(obs, dtype=torch.float32))
        values = critic(on).numpy().astype(np.float64)
    rewards = chunk_rewards / np.sqrt(state["scaler"]["var"] + 1e-8) if cfg.reward_scale_running else chunk_rewards
    next_values = np.append(values[1:], 0.0)
    dones = np.zeros(len(values))
    dones[-1] = 1.0
    terminals = np.zeros_like(dones) if cfg.bootstrap_at_horizon else dones
    adv, _ = gae(rewards, values, next_values, dones, cfg.gamma_env, cfg.gae_lambda, terminals)
    r_chain = adaptor_reward(adv, np.ones_like(adv), nfe, cfg.alpha, cfg.beta, cfg.gamma_s)  # a successful episode
    parts = {"before": pre, **{f"hold_{i + 1}/5": h for i, h in enumerate(np.array_split(hold, 5))}}
    return {
        "env_adv": {k: float(adv[v].mean()) for k, v in parts.items()},
        "adaptor_reward": {k: float(r_chain[v].mean()) for k, v in parts.items()},
        "value": {k: float(values[v].mean()) for k, v in parts.items()},
        "nfe": {k: float(nfe[v].mean()) for k, v in parts.items()},
    }


def main() -> None:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--seeds", default="100000-100005", help="first-last (inclusive)")
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    torch.set_num_threads(1)
    lo, hi = (int(s) for s in a.seeds.split("-"))
    rows = [r for r in (probe(a.checkpoint, s) for s in range(lo, hi + 1)) if r is not None]
    if not rows:
        raise SystemExit("no episode succeeded: there is no hold to probe")
    names = list(rows[0]["nfe_hold_with_group_reset"])
    summary = {
        "checkpoint": a.checkpoint,
        "episodes": len(rows),
        "nfe_before": float(np.mean([r["nfe_before"] for r in rows])),
        "nfe_hold": float(np.mean([r["nfe_hold_replayed"] for r in rows])),
        "nfe_hold_with_group_reset": {n: float(np.mean([r["nfe_hold_with_group_reset"][n] for r in rows])) for n in names},
        "nfe_hold_with_all_reset": float(np.mean([r["nfe_hold_with_all_reset"] for r in rows])),
    }
    if rows[0]["signals"] is not None:
        summary["signals"] = {
            what: {k: float(np.mean([r["signals"][what][k] for r in rows])) for k in rows[0]["signals"][what]}
            for what in rows[0]["signals"]
        }
    print(json.dumps(summary, indent=1))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"summary": summary, "episodes": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
