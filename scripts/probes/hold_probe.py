"""What the adaptor reads when it spends more steps after an episode's first success.

Probe of 2026-12-17. Finding: in the hold after an episode's first success the adaptor reads the
gripper moving away from the object. On Can (can-d3p-s0) setting back ``Can_to_robot0_eef_pos``
alone takes back 90% of the hold's extra NFE (5.30 -> 4.16; 4.04 before the success); no other
part moves it by more than 0.25 (docs/results-notes.md). ``--branch`` needs the run's resume state
(its critic), which a finished run drops from the tree (docs/design.md, "What the repository keeps"):
where it is gone, rerun the run first or read it from an earlier commit.

For each seed: one episode with the D3P sampler (as evaluated: eta = 0, the adaptor's mean stride),
keeping the observation of every chunk. The chunks that start at or after the first successful
step (the "hold") are then sampled again, each with its own fixed noise: as observed, and with one
part of the observation (one robosuite key of d3p_sim's flat observation) set back to its value in
the last chunk before the success. A part whose reset brings the hold's NFE back down is what the
adaptor reads there. Episodes without a success are skipped. With the run's resume state, it also
gives what the run's own critic and eq. 5 make of the same episodes, and with ``--branch`` whether
a hold chunk played with one denoising step fewer or more would have earned more (see ``branch``).

    .venv/bin/python scripts/probes/hold_probe.py checkpoints/can-d3p-s0 --seeds 100000-100005 --out results/rl/can/d3p-s0/hold-probe.json --branch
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
    if not len(pre) or not len(hold):  # solved in the first chunk, or in the last: nothing to compare
        return None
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


def run_critic(checkpoint: str, obs_dim: int):
    """(config, env critic, reward scale) of a run, from its resume state; None without one."""
    from d3p_training.resume import load_state
    from d3p_training.rl.config import RLConfig
    from d3p_training.rl.critics import ObsCritic
    from d3p_training.rl.ppo import RunningRewardScaler

    state = load_state(Path(checkpoint))
    if state is None:
        return None
    cfg = RLConfig.from_dict(state["config"])
    critic = ObsCritic(obs_dim, cfg.critic_hidden)
    critic.load_state_dict(state["critic"])
    scaler = RunningRewardScaler(cfg.n_envs, cfg.gamma_env)
    scaler.load_state_dict(state["scaler"])
    return cfg, critic.eval(), scaler.scale if cfg.reward_scale_running else 1.0


def training_signals(checkpoint: str, policy, obs, chunk_rewards, nfe, pre, hold) -> dict | None:
    """What the run's own critic and eq. 5 make of this episode, had it been a rollout: the env
    advantage Â (GAE over chunks with the run's γ, λ, reward scale and terminal horizon) and the
    adaptor's chain reward, before the success and by fifth of the hold. From the run's resume
    state; None for a run committed without one."""
    import torch

    from d3p_training.rl.ppo import adaptor_reward, rollout_gae

    run = run_critic(checkpoint, obs.shape[1])
    if run is None:
        return None
    cfg, critic, scale = run
    with torch.no_grad():
        on = policy.normalizer.normalize_obs(torch.as_tensor(obs, dtype=torch.float32))
        values = critic(on).numpy().astype(np.float64)
    dones = np.zeros(len(values), bool)
    dones[-1] = True  # one whole episode; its end is bootstrapped from V = 0
    adv, _ = rollout_gae(
        chunk_rewards * scale, values, np.zeros_like(values), dones, cfg.gamma_env, cfg.gae_lambda, cfg.bootstrap_at_horizon
    )
    r_chain = adaptor_reward(adv, np.ones_like(adv), nfe, cfg.alpha, cfg.beta, cfg.gamma_s)  # a successful episode
    parts = {"before": pre, **{f"hold_{i + 1}/5": h for i, h in enumerate(np.array_split(hold, 5))}}
    return {
        "env_adv": {k: float(adv[v].mean()) for k, v in parts.items()},
        "adaptor_reward": {k: float(r_chain[v].mean()) for k, v in parts.items()},
        "value": {k: float(values[v].mean()) for k, v in parts.items()},
        "nfe": {k: float(nfe[v].mean()) for k, v in parts.items()},
    }


def branch(checkpoint: str, seed: int) -> dict | None:
    """Does a hold chunk denoised with one step fewer or more earn a different env advantage? At each
    chunk from the first success on, the simulator state is saved and the chunk is played three
    times from it, with the adaptor's chain held to its own NFE n, n - 1 and n + 1 (the same noise):
    Â = r·scale + γ·V(o') − V(o) with the run's critic, and eq. 5's chain reward for it. Returns the
    mean differences against n, or None (no resume state, or no success)."""
    import mujoco
    import torch

    from d3p_policy import load_checkpoint
    from d3p_sim import TaskEnv
    from d3p_training.rl.ppo import adaptor_reward

    policy = load_checkpoint(checkpoint)
    run = run_critic(checkpoint, policy.spec.obs_dim)
    if run is None:
        return None
    cfg, critic, scale = run

    def value(o: np.ndarray) -> float:
        with torch.no_grad():
            return float(critic(policy.normalizer.normalize_obs(torch.as_tensor(o[None], dtype=torch.float32)))[0])

    env = TaskEnv(policy.spec.task)
    ta, horizon = policy.spec.act_steps, env.spec.horizon
    m, d = env.raw.sim.model._model, env.raw.sim.data._data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION  # everything mj_step reads, warm start included
    obs, g, solved, t = env.reset(seed=seed), torch.Generator().manual_seed(seed), False, 0
    diffs: dict[int, list[tuple[float, float]]] = {-1: [], 1: []}  # n - 1 needs n > 1, n + 1 needs n < 10
    hold = 0
    while t < horizon:
        actions, chain = policy.sample(obs[None], "d3p", generator=g)
        own = int(chain.nfe[0])
        if solved:
            hold += 1
            state = np.empty(mujoco.mj_stateSize(m, spec))
            mujoco.mj_getState(m, d, state, spec)
            got = {}
            for n in (own - 1, own, own + 1):
                if not 1 <= n <= policy.schedule.num_levels:
                    continue
                mujoco.mj_setState(m, d, state, spec)
                mujoco.mj_forward(m, d)
                a, _ = policy.sample(obs[None], "d3p", generator=torch.Generator().manual_seed(seed + t), min_nfe=n, max_nfe=n)
                r = 0.0
                for row in a[0, : min(ta, horizon - t)]:
                    o2, rr, _ = env.step(row)
                    r += rr
                adv = r * scale + cfg.gamma_env * value(o2) - value(obs)
                got[n] = (adv, float(adaptor_reward(np.array([adv]), np.ones(1), np.array([n]), cfg.alpha, cfg.beta, cfg.gamma_s)[0]))
            mujoco.mj_setState(m, d, state, spec)
            mujoco.mj_forward(m, d)
            for k in diffs:
                if own + k in got:
                    diffs[k].append((got[own + k][0] - got[own][0], got[own + k][1] - got[own][1]))
        for row in actions[0, : policy.spec.act_steps]:
            obs, _, ok = env.step(row)
            t += 1
            solved = solved or ok
            if t >= horizon:
                break
    env.close()
    if not hold:
        return None
    out = {"seed": seed, "hold_chunks": hold}
    for k, rows in diffs.items():
        out[f"nfe{k:+d}"] = {
            "env_adv": float(np.mean([x for x, _ in rows])) if rows else None,
            "adaptor_reward": float(np.mean([y for _, y in rows])) if rows else None,
            "chunks": len(rows),
        }
    return out


def main() -> None:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--seeds", default="100000-100005", help="first-last (inclusive)")
    p.add_argument("--out", type=Path)
    p.add_argument("--branch", action="store_true", help="also replay each hold chunk with one step fewer and more (see branch())")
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
    branches = [b for b in (branch(a.checkpoint, s) for s in range(lo, hi + 1)) if b is not None] if a.branch else []
    if branches:  # each difference weighted by the chunks it was measured on
        summary["branch"] = {}
        for k in ("nfe-1", "nfe+1"):
            measured = [b[k] for b in branches if b[k]["chunks"]]
            summary["branch"][k] = {
                m: float(np.average([x[m] for x in measured], weights=[x["chunks"] for x in measured])) if measured else None
                for m in ("env_adv", "adaptor_reward")
            }
            summary["branch"][k]["chunks"] = sum(x["chunks"] for x in measured)
        summary["branch"]["hold_chunks"] = sum(b["hold_chunks"] for b in branches)
    print(json.dumps(summary, indent=1))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"summary": summary, "episodes": rows, "branches": branches}, indent=1) + "\n")


if __name__ == "__main__":
    main()
