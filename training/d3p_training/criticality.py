"""The paper's empirical study: which actions are crucial, measured by perturbed returns.

Algorithm 2 of the paper. Each Monte-Carlo episode runs the expert policy (a diffusion policy that
succeeds > 90% of the time) to the horizon, with Gaussian noise N(0, v²) added to the one action
it executes at a uniformly drawn step t. That episode's discounted return from t on,
J = Σ_{τ ≥ t} γ^(τ − t) r_τ, is the label of the unperturbed pair (o_t, a_t): a low J means a slip
there costs the task, so a_t was crucial. A small MLP D_φ(o, a) regresses J. Its prediction along
an episode of a D3P policy, beside the NFE the adaptor spent on the same chunks, is the study's
figure; ``summary.json`` holds the rank correlation between the two and their means per phase.

Where this differs from Algorithm 2: the predictor is fitted once on every episode after the
rollouts, not every 20 episodes during them (the same buffer, since the paper's buffer of 100,000
samples outgrows no run here; fitting at the end makes the fit independent of the collection
order and lets the rollouts resume), and a 10% split is held out to report R². The return is
summed from the perturbed step on (the paper's sum from τ = 0 with γ^(τ − t) would weight rewards
before t by powers above 1).

With ``paired`` every seed also runs without its perturbation (``unperturbed.jsonl``): the policy's
chains and the environment are seeded, so that twin is the same episode up to the perturbed step,
and the difference of the two returns is what the slip cost, free of how many steps remained.

Episodes are appended to their file as they finish, so an interrupted run resumes. A second D3P
policy of the same task is studied on the same episodes with ``episodes_from`` (the folder of the
study that ran them): the predictor is fitted again on them, and only the D3P half runs.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from d3p_sim import TaskEnv, make_env, run_episode

from .configs import CriticalityConfig
from .evaluate import LocalPolicy, _read_episodes
from .trace import _COLORS, ALL_PHASES, phase_tracker


# --- the Monte-Carlo episodes ---------------------------------------------------------------------
def perturbed_episode(
    policy,
    env: TaskEnv,
    sampler: str,
    seed: int,
    noise_std: float,
    gamma: float,
    horizon: int | None = None,
    perturb: bool = True,
) -> dict[str, Any]:
    """One expert episode with one perturbed action at a step drawn from the seed. Returns the
    perturbed step's observation, unperturbed action, return from that step on and task phase.
    With ``perturb=False`` the same step and noise are drawn but the noise is not added: the
    episode is the perturbed one's counterfactual, identical up to that step."""
    rng = np.random.default_rng([seed, 1])  # the perturbation's own stream (the chains draw from the policy's)
    horizon = horizon or env.spec.horizon
    t_pert = int(rng.integers(0, horizon))
    xi = rng.normal(0.0, noise_std, policy.spec.action_dim)
    record: dict[str, Any] = {}
    phase = phase_tracker(env)

    def slip(t: int, obs: np.ndarray, a: np.ndarray, solved: bool) -> np.ndarray:
        if t == 0:
            phase(obs, solved)  # the tracker reads where the object starts from the reset's observation
        if t != t_pert:
            return a
        record.update(obs=obs.tolist(), action=np.asarray(a).tolist(), phase=phase(obs, solved))
        return a + xi if perturb else a

    ep = run_episode(env, LocalPolicy(policy, sampler, seed), seed=seed, horizon=horizon, on_action=slip)
    r = np.asarray(ep.rewards[t_pert:])
    ret = float((r * gamma ** np.arange(len(r))).sum())
    return {"seed": seed, "t": t_pert, "return": ret, "success": ep.success, **record}


_POLICY = None
_ENV: TaskEnv | None = None


def _init_worker(checkpoint: str) -> None:
    global _POLICY, _ENV
    import torch

    from d3p_policy import load_checkpoint

    torch.set_num_threads(1)
    _POLICY = load_checkpoint(checkpoint)
    _ENV = make_env(_POLICY.spec.task)


def _work(args: tuple[int, str, float, float, int | None, bool]) -> dict[str, Any]:
    seed, sampler, std, gamma, horizon, perturb = args
    assert _POLICY is not None and _ENV is not None
    t0 = time.time()
    row = perturbed_episode(_POLICY, _ENV, sampler, seed, std, gamma, horizon, perturb)
    row["wall_s"] = round(time.time() - t0, 2)
    return row


# What must match for one study to use another's Monte-Carlo episodes (``episodes_from``).
SHARED_SETTINGS = ("sampler", "noise_std", "gamma", "horizon", "paired")


class EpisodeSourceError(ValueError):
    """``episodes_from`` names a folder whose episodes this study cannot use."""


def check_episode_source(cfg: CriticalityConfig, expert_sha256: str) -> None:
    """Refuse ``cfg.episodes_from`` unless it is a finished study of the same expert weights, under
    the same Monte-Carlo settings, that holds every seed ``cfg`` asks for."""
    src = Path(cfg.episodes_from)  # type: ignore[arg-type]
    try:
        theirs = json.loads((src / "summary.json").read_text())
    except FileNotFoundError:
        raise EpisodeSourceError(f"--episodes-from {src}: no summary.json there (not a finished criticality study)") from None
    if theirs.get("expert_sha256") != expert_sha256:
        raise EpisodeSourceError(f"--episodes-from {src}: its episodes are of another expert ({theirs.get('expert')}), not {cfg.expert}")
    mine = asdict(cfg)
    differ = [f"{k} {theirs['config'].get(k)!r} there, {mine[k]!r} here" for k in SHARED_SETTINGS if theirs["config"].get(k) != mine[k]]
    if differ:
        raise EpisodeSourceError(f"--episodes-from {src}: its episodes were run with other settings ({'; '.join(differ)})")
    lo, n = theirs["config"]["seed"], theirs["config"]["episodes"]
    if not (lo <= cfg.seed and cfg.seed + cfg.episodes <= lo + n):
        raise EpisodeSourceError(
            f"--episodes-from {src}: it holds seeds {lo}-{lo + n - 1}, this study asks for {cfg.seed}-{cfg.seed + cfg.episodes - 1}"
        )


def collect(cfg: CriticalityConfig) -> list[dict[str, Any]]:
    """Run the episodes not yet in ``episodes.jsonl`` (and, paired, their unperturbed twins not yet
    in ``unperturbed.jsonl``); return every episode of this config's seeds, a paired one with its
    twin's ``return_unperturbed`` and ``success_unperturbed``. With ``episodes_from`` nothing runs:
    the episodes are read from that study's files (checked by ``check_episode_source``)."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    src = cfg.out if cfg.episodes_from is None else Path(cfg.episodes_from)
    files = {True: src / "episodes.jsonl", False: src / "unperturbed.jsonl"}
    todo = []
    for perturb in (True, False) if cfg.paired else (True,):
        done = {r["seed"] for r in _read_episodes(files[perturb])}
        todo += [(s, cfg.sampler, cfg.noise_std, cfg.gamma, cfg.horizon, perturb) for s in seeds if s not in done]
    if todo and cfg.episodes_from is not None:
        raise EpisodeSourceError(f"--episodes-from {src}: {len(todo)} of the episodes asked for are missing there; finish that study first")
    if todo:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(
            min(cfg.workers, len(todo)), mp_context=ctx, initializer=_init_worker, initargs=(str(cfg.expert),)
        ) as pool:
            futures = {pool.submit(_work, job): job[-1] for job in todo}
            with tqdm(total=len(todo), desc="criticality episodes", unit="ep") as bar:
                for fut in as_completed(futures):
                    with open(files[futures[fut]], "a") as f:
                        f.write(json.dumps(fut.result()) + "\n")
                    bar.update(1)
    wanted = set(seeds)
    rows = sorted((r for r in _read_episodes(files[True]) if r["seed"] in wanted), key=lambda r: r["seed"])
    if cfg.paired:
        twins = {r["seed"]: r for r in _read_episodes(files[False]) if r["seed"] in wanted}
        for r in rows:
            twin = twins[r["seed"]]
            if twin["t"] != r["t"] or twin["obs"] != r["obs"]:  # the same seed must replay the same episode up to t
                raise RuntimeError(f"seed {r['seed']}: the unperturbed episode diverged before step {r['t']}; rerun both files")
            r["return_unperturbed"], r["success_unperturbed"] = twin["return"], twin["success"]
    return rows


# --- the return predictor D_φ ---------------------------------------------------------------------
def fit_predictor(cfg: CriticalityConfig, rows: list[dict[str, Any]], normalize_obs) -> tuple[Any, dict[str, Any], Any]:
    """D_φ(o, a): an MLP on the normalised observation and the action, trained by MSE on the
    standardised return; 10% of the episodes held out. Returns (predict(obs, actions) → J, stats,
    the network; its output × return_std + return_mean is J)."""
    import torch
    from torch import nn

    torch.manual_seed(cfg.seed)
    obs = np.asarray([r["obs"] for r in rows], np.float32)
    act = np.asarray([r["action"] for r in rows], np.float32)
    ret = np.asarray([r["return"] for r in rows], np.float32)
    x = torch.cat([normalize_obs(torch.as_tensor(obs)), torch.as_tensor(act)], dim=1)
    mu, sd = float(ret.mean()), float(ret.std() + 1e-6)
    y = torch.as_tensor((ret - mu) / sd)
    perm = torch.randperm(len(rows), generator=torch.Generator().manual_seed(cfg.seed))
    n_val = max(1, len(rows) // 10)
    val, train = perm[:n_val], perm[n_val:]
    net = nn.Sequential(
        nn.Linear(x.shape[1], cfg.hidden), nn.Mish(), nn.Linear(cfg.hidden, cfg.hidden), nn.Mish(), nn.Linear(cfg.hidden, 1)
    )
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    losses = []
    for _ in range(cfg.epochs):
        order = train[torch.randperm(len(train), generator=gen)]
        for i in range(0, len(order), cfg.batch_size):
            b = order[i : i + cfg.batch_size]
            loss = (net(x[b]).squeeze(-1) - y[b]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        losses.append(loss.item())
    net.eval()
    with torch.no_grad():
        pred_val = net(x[val]).squeeze(-1).numpy() * sd + mu
    r2 = 1 - float(((pred_val - ret[val.numpy()]) ** 2).sum() / max(((ret[val.numpy()] - ret[val.numpy()].mean()) ** 2).sum(), 1e-9))

    def predict(o: np.ndarray, a: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            inp = torch.cat([normalize_obs(torch.as_tensor(np.asarray(o, np.float32))), torch.as_tensor(np.asarray(a, np.float32))], dim=1)
            return net(inp).squeeze(-1).numpy() * sd + mu

    stats = {
        "train_samples": int(len(train)),
        "val_samples": int(n_val),
        "val_r2": r2,
        "final_train_loss": losses[-1],
        "return_mean": mu,
        "return_std": sd,
    }
    return predict, stats, net


# --- D3P's NFE beside the predicted return ----------------------------------------------------------
def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's ρ: the Pearson correlation of the ranks (average ranks for ties)."""

    def ranks(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        for value in np.unique(v):  # ties share their mean rank
            tie = v == value
            r[tie] = r[tie].mean()
        return r

    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def _json_float(x: float) -> float | None:
    return None if np.isnan(x) else float(x)


def _mean_or_none(xs: list[float]) -> float | None:
    return float(np.mean(xs)) if xs else None


def mc_by_phase(rows: list[dict[str, Any]], paired: bool = False) -> dict[str, dict[str, Any]]:
    """The Monte-Carlo episodes by the phase of the perturbed step: how many, their mean return,
    the share that still succeeded (the return also counts the steps left after the slip; success
    does not) and the mean step; paired, the mean return the slip cost and the twins' success."""
    out = {}
    for p in ALL_PHASES:
        mine = [r for r in rows if r["phase"] == p]
        if not mine:
            continue
        out[p] = {
            "episodes": len(mine),
            "return_mean": float(np.mean([r["return"] for r in mine])),
            "success_rate": float(np.mean([r["success"] for r in mine])),
            "step_mean": float(np.mean([r["t"] for r in mine])),
        }
        if paired:
            out[p]["return_drop_mean"] = float(np.mean([r["return_unperturbed"] - r["return"] for r in mine]))
            out[p]["success_unperturbed_rate"] = float(np.mean([r["success_unperturbed"] for r in mine]))
    return out


def _after_success(episode: dict[str, Any], chunk: dict[str, Any]) -> bool:
    first = episode["first_success_step"]
    return first is not None and chunk["t"] > first


def d3p_by_phase(chunks: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per phase of D3P's chunks: how many, D_φ's mean prediction, the mean NFE, and the rank
    correlation of criticality (−D_φ) with NFE inside the phase (None below 3 chunks or when
    either is constant)."""
    out = {}
    for p in ALL_PHASES:
        mask = np.array([c["phase"] == p for c in chunks])
        if not mask.any():
            continue
        pr = np.array([c["predicted_return"] for c in chunks])[mask]
        nfe = np.array([c["nfe"] for c in chunks], float)[mask]
        out[p] = {
            "chunks": int(mask.sum()),
            "predicted_return_mean": float(pr.mean()),
            "nfe_mean": float(nfe.mean()),
            "spearman_criticality_nfe": _json_float(rank_correlation(-pr, nfe)) if mask.sum() > 2 else None,
        }
    return out


def d3p_episodes(checkpoint: Path, seeds: list[int], predict, horizon: int | None = None) -> list[dict[str, Any]]:
    """D3P episodes with, per chunk, its NFE, phase and D_φ's prediction at its first step."""
    import torch

    from d3p_policy import load_checkpoint

    torch.set_num_threads(1)
    policy = load_checkpoint(checkpoint)
    env = make_env(policy.spec.task)
    out = [_d3p_episode(policy, env, seed, predict, horizon) for seed in seeds]
    env.close()
    return out


def _d3p_episode(policy, env: TaskEnv, seed: int, predict, horizon: int | None) -> dict[str, Any]:
    act = LocalPolicy(policy, "d3p", seed)
    pairs: list[tuple[np.ndarray, np.ndarray]] = []

    def recording(obs: np.ndarray):
        chunk = act(obs)
        pairs.append((obs.copy(), np.asarray(chunk.actions[0])))
        return chunk

    phase = phase_tracker(env)
    ep = run_episode(env, recording, seed=seed, horizon=horizon, on_chunk=lambda t, obs, solved: {"phase": phase(obs, solved)})
    pred = predict(np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs]))
    chunks = [{"t": c["t"], "nfe": c["nfe"], "phase": c["phase"], "predicted_return": float(v)} for c, v in zip(ep.chunks, pred)]
    return {"seed": seed, "success": ep.success, "first_success_step": ep.first_success_step, "chunks": chunks}


def plot(task: str, episode: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chunks = episode["chunks"]
    t = np.array([c["t"] for c in chunks])
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for ax in (top, bottom):
        for c, c_next in zip(chunks, [*chunks[1:], None]):
            end = c_next["t"] if c_next else c["t"] + 4
            ax.axvspan(c["t"], end, color=_COLORS[c["phase"]], lw=0)
    top.plot(t, [c["predicted_return"] for c in chunks], color="#1f4e79")
    top.set_ylabel("predicted return D_φ(o, a)")
    top.set_title(f"{task}: action criticality (low = crucial) and D3P's NFE, seed {episode['seed']}")
    bottom.step(t, [c["nfe"] for c in chunks], where="post", color="#990000")
    bottom.set_ylabel("D3P NFE")
    bottom.set_xlabel("environment step")
    handles = [plt.Rectangle((0, 0), 1, 1, color=_COLORS[p]) for p in ALL_PHASES if any(c["phase"] == p for c in chunks)]
    top.legend(handles, [p for p in ALL_PHASES if any(c["phase"] == p for c in chunks)], loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(cfg: CriticalityConfig) -> dict[str, Any]:
    """Collect (or finish) the episodes, fit D_φ (``predictor.safetensors``), read D3P's episodes;
    write summary.json (and the figure)."""
    from safetensors.torch import save_file

    from d3p_policy import load_checkpoint, read_manifest

    t0 = time.time()
    if cfg.episodes_from is not None:
        check_episode_source(cfg, read_manifest(cfg.expert)["weights"]["sha256"])
    rows = collect(cfg)
    expert = load_checkpoint(cfg.expert)
    predict, fit, net = fit_predictor(cfg, rows, expert.normalizer.normalize_obs)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(cfg.out / "predictor.safetensors"))
    by_phase_mc = mc_by_phase(rows, cfg.paired)
    summary: dict[str, Any] = {
        "task": expert.spec.task,
        "expert": str(cfg.expert),
        "expert_sha256": read_manifest(cfg.expert)["weights"]["sha256"],
        "command": " ".join(cfg.command),
        "config": json.loads(json.dumps(asdict(cfg), default=str)),
        "episodes": len(rows),
        "expert_success_rate": float(np.mean([r["success"] for r in rows])),
        "episode_wall_s_mean": float(np.mean([r["wall_s"] for r in rows])),
        "predictor": fit,
        "perturbed_return_by_phase": by_phase_mc,
    }
    if cfg.d3p is not None:
        eps = d3p_episodes(cfg.d3p, cfg.trace_seeds, predict, cfg.horizon)
        chunks = [c for e in eps for c in e["chunks"]]
        pr, nfe = np.array([c["predicted_return"] for c in chunks]), np.array([c["nfe"] for c in chunks], float)
        summary["d3p"] = {
            "checkpoint": str(cfg.d3p),
            "seeds": cfg.trace_seeds,
            "chunks": len(chunks),
            # criticality is a low predicted return: a positive ρ(−D_φ, NFE) means more steps where slips cost more
            "spearman_criticality_nfe": _json_float(rank_correlation(-pr, nfe)),
            "by_phase": d3p_by_phase(chunks),
            # "place" holds both the alignment and, once solved, keeping the nut on the peg
            "nfe_mean_before_success": _mean_or_none([c["nfe"] for e in eps for c in e["chunks"] if not _after_success(e, c)]),
            "nfe_mean_after_success": _mean_or_none([c["nfe"] for e in eps for c in e["chunks"] if _after_success(e, c)]),
        }
        (cfg.out / "d3p_episodes.json").write_text(json.dumps(eps) + "\n")
        plot(expert.spec.task, eps[0], cfg.out / "criticality.png")
    summary["wall_time_s_this_run"] = round(time.time() - t0, 1)
    (cfg.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
