"""Collect scripted demonstrations in parallel processes into a robomimic-layout HDF5 file."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from tqdm import tqdm

from d3p_sim import TaskEnv, get_task, make_env

from .configs import CheckExpertConfig, CollectConfig
from .data import Episode, write_dataset
from .experts import ExpertConfig, make_expert

_ENV: TaskEnv | None = None


def expert_settings(cfg: CollectConfig) -> ExpertConfig:
    """The expert's settings of a collection (its fields of the same names); raises ValueError
    naming the first one out of range."""
    return ExpertConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ExpertConfig)})


def _init_worker(task: str) -> None:
    global _ENV
    import torch

    torch.set_num_threads(1)
    _ENV = make_env(task)


def rollout_expert(
    env: TaskEnv, seed: int, config: ExpertConfig, post_success_steps: int
) -> tuple[Episode, bool, list[str], dict[str, str]]:
    """One expert episode from the initial state of ``seed``. Stops ``post_success_steps`` after the
    first success, or at the horizon. Returns (episode, succeeded, what the expert started again,
    the strategies it drew)."""
    env.reset(seed=seed)
    expert = make_expert(env.spec.name, config, seed=seed)
    expert.reset(env)
    obs: dict[str, list[np.ndarray]] = {k: [] for k in env.spec.obs_keys}
    actions, rewards, states = [], [], []
    first_success = None
    for t in range(env.spec.horizon):
        for k, v in env.observation().items():
            obs[k].append(v)
        states.append(env.sim_state())
        clean, noisy = expert.act(env)
        _, reward, success = env.step(noisy)
        actions.append(clean.astype(np.float32))
        rewards.append(reward)
        if success and first_success is None:
            first_success = t
        if first_success is not None and t - first_success >= post_success_steps:
            break
    n = len(actions)
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    ep = Episode(
        obs={k: np.stack(v) for k, v in obs.items()},
        actions=np.stack(actions),
        rewards=np.asarray(rewards, dtype=np.float32),
        dones=dones,
        states=np.stack(states),
        seed=seed,
    )
    return ep, first_success is not None, list(expert.recoveries), dict(expert.strategy)


def _work(args: tuple[int, ExpertConfig, int]) -> tuple[Episode, bool, list[str], dict[str, str]]:
    seed, config, post = args
    assert _ENV is not None
    return rollout_expert(_ENV, seed, config, post)


def collect(cfg: CollectConfig) -> dict:
    """Run experts until ``num_demos`` successful episodes are in hand; write them. Returns stats."""
    spec = get_task(cfg.task)
    start = time.time()
    kept: list[Episode] = []
    tried = succeeded = 0
    recoveries: dict[str, int] = {}  # in the kept episodes
    strategies: dict[str, int] = {}  # "name: choice" -> kept episodes that drew it
    expert = expert_settings(cfg)
    workers = max(1, min(cfg.workers, cfg.num_demos))
    max_tries = cfg.num_demos * 3
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(cfg.task,)) as pool:
        with tqdm(total=cfg.num_demos, desc=f"collect {cfg.task}", unit="demo") as bar:
            next_seed = cfg.seed
            while len(kept) < cfg.num_demos and tried < max_tries:
                batch = [(next_seed + i, expert, cfg.post_success_steps) for i in range(workers * 4)]
                next_seed += len(batch)
                for ep, ok, redone, drew in pool.map(_work, batch):
                    tried += 1
                    succeeded += ok
                    if ok and len(kept) < cfg.num_demos:
                        kept.append(ep)
                        for why in redone:
                            recoveries[why] = recoveries.get(why, 0) + 1
                        for name, choice in drew.items():
                            strategies[f"{name}: {choice}"] = strategies.get(f"{name}: {choice}", 0) + 1
                        bar.update(1)
                bar.set_postfix(success=f"{len(kept)}/{tried}")
    if len(kept) < cfg.num_demos:
        raise RuntimeError(f"only {len(kept)} of {tried} expert episodes succeeded; wanted {cfg.num_demos}")
    env = make_env(cfg.task)
    env.reset(seed=0)
    wall = time.time() - start
    stats = {
        "task": cfg.task,
        "demos": len(kept),
        "attempts": tried,
        "expert_success_rate": succeeded / tried,
        "action_noise": cfg.action_noise,
        "jitter": cfg.jitter,
        "fault_rate": cfg.fault_rate,
        "grasp_yaw": cfg.grasp_yaw,
        "turn_fault_rate": cfg.turn_fault_rate,
        "style": cfg.style,
        "idle": cfg.idle,
        "strategies_in_demos": dict(sorted(strategies.items())),
        "recoveries_in_demos": recoveries,
        "mean_length": float(np.mean([len(e) for e in kept])),
        "wall_time_s": round(wall, 1),
        "obs_keys": list(spec.obs_keys),
        "obs_shapes": env.obs_shapes(),
    }
    write_dataset(cfg.out, kept, env.env_args(), extra_attrs={"d3p_collect": stats, "horizon": spec.horizon})
    env.close()
    return stats


def check_expert(cfg: CheckExpertConfig) -> dict:
    """Success rate of the scripted expert over exactly ``cfg.episodes`` seeded episodes."""
    start = time.time()
    ctx = mp.get_context("spawn")
    config = ExpertConfig(action_noise=cfg.action_noise, jitter=cfg.jitter, grasp_yaw=cfg.grasp_yaw, style=cfg.style)
    jobs = [(cfg.seed + i, config, 0) for i in range(cfg.episodes)]
    workers = max(1, min(cfg.workers, cfg.episodes))
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(cfg.task,)) as pool:
        results = list(tqdm(pool.map(_work, jobs), total=cfg.episodes, desc=f"expert {cfg.task}", unit="ep"))
    ok = [s for _, s, _, _ in results]
    failed = [cfg.seed + i for i, s in enumerate(ok) if not s]
    return {
        "task": cfg.task,
        "episodes": cfg.episodes,
        "successes": int(sum(ok)),
        "success_rate": float(np.mean(ok)),
        "failed_seeds": failed,
        "action_noise": cfg.action_noise,
        "jitter": cfg.jitter,
        "grasp_yaw": cfg.grasp_yaw,
        "style": cfg.style,
        "by_strategy": _by_strategy(results),
        "wall_time_s": round(time.time() - start, 1),
    }


def _by_strategy(results: list[tuple[Episode, bool, list[str], dict[str, str]]]) -> dict[str, dict[str, float]]:
    """Success rate and episode count of each drawn "name: choice" (empty for scripted experts)."""
    out: dict[str, list[bool]] = {}
    for _, ok, _, drew in results:
        for name, choice in drew.items():
            out.setdefault(f"{name}: {choice}", []).append(ok)
    return {k: {"episodes": len(v), "success_rate": float(np.mean(v))} for k, v in sorted(out.items())}
