"""Evaluate a checkpoint with one or more samplers in parallel environment processes.

Every sampler runs on the same initial states (episode seeds), episodes run to the horizon, and
each finished episode is appended to ``episodes-<sampler>.jsonl`` at once, so an interrupted
evaluation resumes where it stopped. ``summary.json`` and a success/return-vs-NFE plot are
rebuilt from those files at the end. An output folder belongs to one checkpoint and horizon
(``source.json``): finishing it with another is refused, so episodes of two policies never mix.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from d3p_policy import DiffusionPolicy, check_sampler, load_checkpoint, read_manifest
from d3p_sim import Chunk, TaskEnv, make_env, run_episode

from .configs import EvalConfig

_POLICY: DiffusionPolicy | None = None
_ENV: TaskEnv | None = None


def _init_worker(checkpoint: str, device: str) -> None:
    global _POLICY, _ENV
    import torch

    torch.set_num_threads(1)
    _POLICY = load_checkpoint(checkpoint, device=device)
    _ENV = make_env(_POLICY.spec.task)


class LocalPolicy:
    """``policy`` in this process as ``d3p_sim.run_episode`` asks for it: one chunk (its first Ta
    rows) per flat observation, the chain's noise drawn from a generator seeded with ``seed``.
    ``inference_s`` sums the time spent sampling."""

    def __init__(self, policy: DiffusionPolicy, sampler: str, seed: int):
        import torch

        self.policy, self.sampler = policy, sampler
        self.generator = torch.Generator().manual_seed(seed)
        self.stream = policy.stream(sampler, self.generator)  # one per episode: a falcon stream's history is the episode's
        self.inference_s = 0.0

    def __call__(self, obs: np.ndarray) -> Chunk:
        t0 = time.perf_counter()
        actions, chain = self.stream(obs[None])
        self.inference_s += time.perf_counter() - t0
        return Chunk(actions[0, : self.policy.spec.act_steps], int(chain.nfe[0]), list(chain.levels[0]))


def episode_record(policy: DiffusionPolicy, env: TaskEnv, sampler: str, seed: int, horizon: int | None = None) -> dict[str, Any]:
    """One episode (``d3p_sim.run_episode``) executing Ta actions of each sampled chunk, as the
    per-episode record an evaluation writes."""
    t0 = time.time()
    act = LocalPolicy(policy, sampler, seed)
    ep = run_episode(env, act, seed=seed, horizon=horizon)
    nfe = [c["nfe"] for c in ep.chunks]
    return {
        "seed": seed,
        "sampler": sampler,
        "success": ep.success,
        "return": ep.total_return,
        "first_success_step": ep.first_success_step,
        "nfe_mean": float(np.mean(nfe)),
        "nfe": nfe,
        "chunks": len(nfe),
        "inference_s": round(act.inference_s, 4),
        "wall_s": round(time.time() - t0, 3),
    }


def _work(args: tuple[str, int, int | None]) -> dict[str, Any]:
    sampler, seed, horizon = args
    assert _POLICY is not None and _ENV is not None
    return episode_record(_POLICY, _ENV, sampler, seed, horizon)


def _episodes_path(out: Path, sampler: str) -> Path:
    return out / f"episodes-{sampler.replace(':', '')}.jsonl"


def _read_episodes(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut short by an interruption: that episode runs again
    return rows


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, return, first-success step and NFE per action over episodes."""
    nfe_all = np.concatenate([np.asarray(r["nfe"], dtype=float) for r in rows]) if rows else np.zeros(0)
    firsts = [r["first_success_step"] for r in rows if r["first_success_step"] is not None]
    returns = np.asarray([r["return"] for r in rows], dtype=float)
    return {
        "episodes": len(rows),
        "success_rate": float(np.mean([r["success"] for r in rows])) if rows else 0.0,
        "successes": int(sum(r["success"] for r in rows)),
        "return_mean": float(returns.mean()) if rows else 0.0,
        "return_std": float(returns.std()) if rows else 0.0,
        "first_success_step_mean": float(np.mean(firsts)) if firsts else None,
        "nfe_mean": float(nfe_all.mean()) if nfe_all.size else 0.0,
        "nfe_std": float(nfe_all.std()) if nfe_all.size else 0.0,
        "nfe_total": int(nfe_all.sum()),
        "episode_wall_s_mean": float(np.mean([r["wall_s"] for r in rows])) if rows else 0.0,
        "inference_s_per_chunk": float(sum(r["inference_s"] for r in rows) / max(sum(r["chunks"] for r in rows), 1)),
    }


def plot_summary(summaries: dict[str, dict[str, Any]], path: Path, title: str) -> None:
    """Success rate and mean return against mean NFE per action, one point per sampler."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    fixed = sorted(((s["nfe_mean"], s, n) for n, s in summaries.items() if n.startswith("fixed")), key=lambda v: v[0])
    other = [(s["nfe_mean"], s, n) for n, s in summaries.items() if not n.startswith("fixed")]
    for ax, key, label in ((axes[0], "success_rate", "success rate"), (axes[1], "return_mean", "mean episodic return")):
        if fixed:
            ax.plot([f[0] for f in fixed], [f[1][key] for f in fixed], "o-", label="fixed K steps")
            for x, s, n in fixed:
                ax.annotate(n.split(":")[1], (x, s[key]), textcoords="offset points", xytext=(4, 4), fontsize=8)
        for x, s, n in other:
            ax.plot([x], [s[key]], "*", markersize=14, label=n)
        ax.set_xlabel("NFE per action")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


class OutputFolderError(ValueError):
    """The output folder holds another evaluation's episodes."""


def _claim(out: Path, checkpoint: Path, sha256: str, horizon: int | None) -> None:
    """Refuse an output folder holding episodes of another checkpoint or horizon; else mark it ours.

    The owner is read from ``source.json`` (written before the first episode) or, for folders
    made before it existed, from ``summary.json``.
    """
    mine = {"checkpoint": str(checkpoint), "checkpoint_sha256": sha256, "horizon": horizon}
    for name in ("source.json", "summary.json"):
        path = out / name
        if not path.exists():
            continue
        try:
            theirs = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise OutputFolderError(f"{path} is not valid JSON ({e}); move the folder aside or use another --out") from e
        if theirs.get("checkpoint_sha256") != sha256:
            raise OutputFolderError(
                f"{out} holds episodes of {theirs.get('checkpoint')} (weights sha256 {str(theirs.get('checkpoint_sha256'))[:12]}…), "
                f"not of {checkpoint} ({sha256[:12]}…); use another --out, or delete that folder to start over"
            )
        if name == "source.json" and theirs.get("horizon") != horizon:
            raise OutputFolderError(f"{out} holds episodes with horizon {theirs.get('horizon')}, not {horizon}; use another --out")
        break
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "source.json").exists():
        (out / "source.json").write_text(json.dumps(mine, indent=2) + "\n")


def _copy_episodes(src: Path, out: Path, samplers: list[str], seeds: list[int], sha256: str, horizon: int | None) -> int:
    """Append to ``out`` the episodes of ``samplers`` and ``seeds`` that ``src``, an evaluation of
    the same weights and horizon, holds and ``out`` lacks; returns how many. An evaluation episode
    is a function of its seed (the environment's and the chains' noise are seeded from it), so a
    copy is the episode a rerun would give, without its cost."""
    try:
        theirs = json.loads((src / "source.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError) as e:
        raise OutputFolderError(f"--episodes-from {src}: no readable source.json there ({e}); not an evaluation folder") from None
    if theirs.get("checkpoint_sha256") != sha256 or theirs.get("horizon") != horizon:
        raise OutputFolderError(
            f"--episodes-from {src}: its episodes are of {theirs.get('checkpoint')} at horizon {theirs.get('horizon')}, "
            "not of these weights at this horizon"
        )
    wanted, copied = set(seeds), 0
    for s in samplers:
        have = {r["seed"] for r in _read_episodes(_episodes_path(out, s))}
        rows = [r for r in _read_episodes(_episodes_path(src, s)) if r["seed"] in wanted and r["seed"] not in have]
        rows = list({r["seed"]: r for r in sorted(rows, key=lambda r: r["seed"])}.values())  # one per seed
        if rows:
            with open(_episodes_path(out, s), "a") as f:
                f.writelines(json.dumps(r) + "\n" for r in rows)
            copied += len(rows)
    return copied


def evaluate(cfg: EvalConfig) -> dict[str, Any]:
    """Run (or finish) every sampler's episodes; write summary.json and plot.png. Returns the summary."""
    manifest = read_manifest(cfg.checkpoint)
    for s in cfg.samplers:
        check_sampler(s, manifest)
    out = cfg.results
    _claim(out, cfg.checkpoint, manifest["weights"]["sha256"], cfg.horizon)
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    copied = 0
    if cfg.episodes_from is not None:
        copied = _copy_episodes(Path(cfg.episodes_from), out, cfg.samplers, seeds, manifest["weights"]["sha256"], cfg.horizon)
    todo = []
    for s in cfg.samplers:
        done = {r["seed"] for r in _read_episodes(_episodes_path(out, s))}
        todo += [(s, seed, cfg.horizon) for seed in seeds if seed not in done]
    found = cfg.episodes * len(cfg.samplers) - len(todo)  # episodes already in the folder
    start = time.time()
    if todo:
        ctx = mp.get_context("spawn")
        workers = max(1, min(cfg.workers, len(todo)))
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(str(cfg.checkpoint), cfg.device)) as pool:
            futures = [pool.submit(_work, job) for job in todo]
            with tqdm(total=len(todo), desc=f"evaluate {manifest['task']}", unit="ep") as bar:
                for fut in as_completed(futures):
                    row = fut.result()
                    with open(_episodes_path(out, row["sampler"]), "a") as f:
                        f.write(json.dumps(row) + "\n")
                    bar.update(1)
    wall = time.time() - start
    summaries = {}
    for s in cfg.samplers:
        rows = [r for r in _read_episodes(_episodes_path(out, s)) if r["seed"] in set(seeds)]
        summaries[s] = summarize(rows)
    result = {
        "task": manifest["task"],
        "checkpoint": str(cfg.checkpoint),
        "checkpoint_sha256": manifest["weights"]["sha256"],
        "command": " ".join(cfg.command),
        "episodes_per_sampler": cfg.episodes,
        "seeds": [seeds[0], seeds[-1]],
        "workers": cfg.workers,
        "wall_time_s_this_run": round(wall, 1),
        "episodes_this_run": len(todo),
        "samplers": summaries,
    }
    if copied:
        result["episodes_copied"] = {"from": str(cfg.episodes_from), "episodes": copied}
    # The total is known only while every episode in the folder was run by an evaluation that
    # wrote its summary: an interrupted run leaves episodes but not its time. Then it is null.
    result["wall_time_s_total"] = round(wall, 1) if found == 0 else None
    previous = out / "summary.json"
    if previous.exists():
        try:
            old = json.loads(previous.read_text())
            if not todo and json.loads(json.dumps(summaries)) == old.get("samplers"):
                return old  # nothing ran and nothing changed: keep the summary (and its wall times) as written
            timed = old.get("samplers", {})  # the episodes of these samplers the old total covers
            covered = sum(min(int(timed[s].get("episodes", 0)), cfg.episodes) for s in cfg.samplers if s in timed)
            if old.get("wall_time_s_total") is not None and covered == found:
                result["wall_time_s_total"] = round(float(old["wall_time_s_total"]) + wall, 1)
        except (json.JSONDecodeError, ValueError, TypeError, AttributeError):
            pass
    (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    plot_summary(summaries, out / "plot.png", f"{manifest['task']}: {cfg.episodes} episodes per sampler")
    return result
