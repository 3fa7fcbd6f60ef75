"""Where the adaptor spends its denoising steps: one episode, the NFE of every chunk, the task phase.

Phases are labelled from the simulator's state at the start of each chunk, with the same rules on
every task: *approach* (object not lifted, gripper farther than a task radius from it), *grasp*
(within that radius, not lifted), *lift* (object ≥ 1 cm above where it started; for Can and
Square: and still far from its target), *place* (lifted object within 8 cm of the target bin or
peg, or the task already solved). The labels are heuristics for reading the plot, not part of
training.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from d3p_sim import TaskEnv, gate, make_env, run_episode

from .evaluate import LocalPolicy

PHASES = ("approach", "grasp", "lift", "place")  # the robosuite tasks'; gate's are d3p_sim.gate.PHASES
ALL_PHASES = PHASES + tuple(p for p in gate.PHASES if p not in PHASES)  # summaries keep this order
# Distance from the eef to the object's reference point below which the gripper is "at" it (the
# Square nut's reference point is its centre, a handle's length from where it is grasped).
GRASP_RADIUS = {"lift": 0.03, "can": 0.04, "square": 0.08}
_COLORS = {
    "approach": "#cfe2f3",
    "grasp": "#f4cccc",
    "lift": "#d9ead3",
    "place": "#fff2cc",
    "start": "#ead1dc",
    "turn": "#f4cccc",
    "exit": "#d9ead3",
    "goal": "#fff2cc",
}


def object_and_eef(task: str, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The object's position and the eef position from a flat observation."""
    if task == "lift":
        return obs[0:3], obs[10:13]
    return obs[7:10], obs[14:17]


def target_xy(env: TaskEnv) -> np.ndarray | None:
    raw = env.raw
    if env.spec.name == "can":
        return np.asarray(raw.target_bin_placements[raw.object_id][:2])
    if env.spec.name == "square":
        return np.asarray(raw.sim.data.body_xpos[raw.peg1_body_id][:2])
    return None


def phase_of(task: str, obs: np.ndarray, z0: float, target: np.ndarray | None, solved: bool) -> str:
    obj, eef = object_and_eef(task, obs)
    lifted = obj[2] - z0 > 0.01
    if solved:
        return "place" if target is not None else "lift"
    if not lifted:
        return "grasp" if np.linalg.norm(obj - eef) <= GRASP_RADIUS[task] else "approach"
    if target is not None and np.linalg.norm(obj[:2] - target) <= 0.08:
        return "place"
    return "lift"


def phases_of(task: str) -> tuple[str, ...]:
    return gate.PHASES if task == "gate" else PHASES


def phase_tracker(env: TaskEnv) -> Any:
    """``phase(obs, solved)`` for one episode of ``env``, the first call on the reset's
    observation: the robosuite tasks' phases need where the object started and where it goes."""
    if env.spec.name == "gate":
        return lambda obs, solved: gate.phase(obs)
    start: dict[str, Any] = {}

    def phase(obs: np.ndarray, solved: bool) -> str:
        if not start:
            start.update(z0=float(object_and_eef(env.spec.name, obs)[0][2]), target=target_xy(env))
        return phase_of(env.spec.name, obs, start["z0"], start["target"], solved)

    return phase


def trace_episode(checkpoint: str | Path, sampler: str = "d3p", seed: int = 100_000, horizon: int | None = None) -> dict[str, Any]:
    """Run one episode; per chunk: env step, NFE, levels visited, phase."""
    import torch

    from d3p_policy import load_checkpoint

    torch.set_num_threads(1)
    policy = load_checkpoint(checkpoint)
    env = make_env(policy.spec.task)
    phase = phase_tracker(env)
    ep = run_episode(
        env, LocalPolicy(policy, sampler, seed), seed=seed, horizon=horizon, on_chunk=lambda t, obs, solved: {"phase": phase(obs, solved)}
    )
    chunks = ep.chunks
    env.close()
    nfe = np.array([c["nfe"] for c in chunks])
    by_phase = nfe_by_phase(chunks, phases_of(policy.spec.task))
    return {
        "checkpoint": str(checkpoint),
        "sampler": sampler,
        "seed": seed,
        "task": policy.spec.task,
        "success": ep.success,
        "first_success_step": ep.first_success_step,
        "return": ep.total_return,
        "nfe_mean": float(nfe.mean()),
        "nfe_by_phase": by_phase,
        "chunks": chunks,
    }


def nfe_by_phase(chunks: list[dict[str, Any]], phases: tuple[str, ...]) -> dict[str, float]:
    """The mean NFE of the chunks labelled with each phase, for the phases that occur, in order."""
    return {p: float(np.mean([c["nfe"] for c in chunks if c["phase"] == p])) for p in phases if any(c["phase"] == p for c in chunks)}


def phase_allocation(checkpoint: str | Path, sampler: str = "d3p", episodes: int = 100, seed: int = 100_000) -> dict[str, Any]:
    """Where a policy spends its steps over ``episodes`` episodes (seeds ``seed``, ``seed + 1``, …):
    success, mean NFE, the mean NFE of the chunks asked for in each phase, and, on a task whose
    critical phases are known (gate: ``d3p_sim.gate.CRITICAL``), the critical phases' mean NFE over
    the other phases' (``critical_over_rest``: 2 or more is an adaptor that allocates) and the
    turn's over the rest's (``turn_over_rest``, the ratio first measured)."""
    import torch

    from d3p_policy import load_checkpoint

    torch.set_num_threads(1)
    policy = load_checkpoint(checkpoint)
    env = make_env(policy.spec.task)
    chunks, success, returns = [], [], []
    for s in range(seed, seed + episodes):
        phase = phase_tracker(env)
        ep = run_episode(
            env, LocalPolicy(policy, sampler, s), seed=s, on_chunk=lambda t, obs, solved, phase=phase: {"phase": phase(obs, solved)}
        )
        chunks += ep.chunks
        success.append(ep.success)
        returns.append(ep.total_return)
    env.close()
    out: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "sampler": sampler,
        "episodes": episodes,
        "seed": seed,
        "success_rate": float(np.mean(success)),
        "return_mean": float(np.mean(returns)),
        "nfe_mean": float(np.mean([c["nfe"] for c in chunks])),
        "nfe_by_phase": nfe_by_phase(chunks, phases_of(policy.spec.task)),
    }
    if policy.spec.task == "gate":
        critical = [c["nfe"] for c in chunks if c["phase"] in gate.CRITICAL]
        other = [c["nfe"] for c in chunks if c["phase"] not in gate.CRITICAL]
        out["critical_over_rest"] = float(np.mean(critical) / np.mean(other))
        turn, rest = ([c["nfe"] for c in chunks if (c["phase"] == "turn") == inside] for inside in (True, False))
        out["turn_over_rest"] = float(np.mean(turn) / np.mean(rest))
    return out


def plot_trace(trace: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chunks = trace["chunks"]
    t = np.array([c["t"] for c in chunks])
    nfe = np.array([c["nfe"] for c in chunks])
    fig, ax = plt.subplots(figsize=(9, 3.2))
    start = 0
    for i in range(1, len(chunks) + 1):
        if i == len(chunks) or chunks[i]["phase"] != chunks[start]["phase"]:
            end = t[i] if i < len(chunks) else t[-1] + (t[1] - t[0] if len(t) > 1 else 1)
            ph = chunks[start]["phase"]
            ax.axvspan(t[start], end, color=_COLORS[ph], lw=0)
            start = i
    ax.step(t, nfe, where="post", color="k", lw=1.4)
    phases = phases_of(trace["task"])
    handles = [plt.Rectangle((0, 0), 1, 1, color=_COLORS[p]) for p in phases]
    ax.legend(handles, [f"{p} (NFE {trace['nfe_by_phase'][p]:.1f})" if p in trace["nfe_by_phase"] else p for p in phases],
              loc="upper right", fontsize=8, ncol=4)  # fmt: skip
    ax.set_ylim(0, 11)
    ax.set_xlabel("environment step")
    ax.set_ylabel("NFE of the chunk")
    outcome = f"success at step {trace['first_success_step']}" if trace["success"] else "no success"
    ax.set_title(
        f"{trace['task']}: NFE per chunk along one episode ({trace['sampler']}, seed {trace['seed']}, {outcome}, mean {trace['nfe_mean']:.2f})",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_trace(checkpoint: str | Path, out: Path, sampler: str = "d3p", seed: int = 100_000, horizon: int | None = None) -> dict[str, Any]:
    trace = trace_episode(checkpoint, sampler, seed, horizon)
    out.mkdir(parents=True, exist_ok=True)
    (out / "trace.json").write_text(json.dumps(trace, indent=1) + "\n")
    plot_trace(trace, out / "nfe_along_episode.png")
    return trace
