"""D3P training (paper Algorithm 1): DPPO on the base policy, PPO on the stride adaptor, three stages.

    stage 1  DPPO with c fixed denoising steps, until the mean episodic return exceeds ζ1
    stage 2  joint training: strides sampled from the adaptor; DPPO on the base policy over the
             variable chains; PPO on the adaptor with the reward of eq. 5
    stage 3  as stage 2 with ``slow_epochs`` update epochs, once the mean NFE is below ζ2

``mode="dppo"`` stays in stage 1 for the whole run: the fixed-step DPPO baseline.

Every iteration appends a row to ``log.csv`` (and TensorBoard under ``tb/``); every
``save_every`` iterations the policy is written as a checkpoint the server and ``evaluate`` load,
and the resume state (``resume.safetensors`` + ``resume.json``: critics, optimisers, reward scaler,
stage, iteration, and the sha256 of the checkpoint's weights, which it does not store a second
time) is replaced with it, so a killed run resumes from its last checkpoint when
the same command runs again, on this machine or from a fresh clone where it is committed. The
random streams need no state of their own: each iteration seeds its rollout noise and minibatch
order from the run's seed and the iteration number. SIGTERM to the trainer (``pkill -TERM -f
"d3p-train rl"``, or a scheduler's preemption notice) stops it after the iteration in progress,
saved, so nothing since the last checkpoint is lost; a second SIGTERM kills it at once.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from d3p_policy import AdaptorStrides, DiffusionPolicy, load_checkpoint, read_manifest, save_checkpoint
from d3p_policy.networks import count_parameters
from d3p_policy.sampling import sample_chain

from ..provenance import git_revision, provenance
from ..resume import RL_PARTS, RLProgress, restore_rl_state, rl_state, save_with_state, truncate_log, upgrade_log_header
from .config import RLConfig
from .critics import AdaptorCritic, ObsCritic
from .ppo import (
    RunningRewardScaler,
    adaptor_reward,
    clip_coefficient,
    clipped_pg_loss,
    denoise_discount,
    dppo_policy_loss,
    gae,
    normalize,
    rollout_gae,
    transition_log_prob,
)
from .ray_envs import RayVecEnv
from .rollout import Rollout, collect, episode_chunk_steps
from .vecenv import EnvWorkerLost, VecEnv
from .warmstart import warm_start_adaptor

MAX_REDOS = 3  # rollouts redone per iteration after a lost environment worker, before giving up
STOPPED_BY_SIGNAL = 143  # the exit status of a run stopped (and saved) on SIGTERM: 128 + 15, as a shell reports it


class _StopOnSigterm:
    """While active, the first SIGTERM only asks the loop to stop after its iteration (it saves,
    then ends); a second one restores the default and kills. Outside the main thread (where
    Python cannot install handlers) it does nothing."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        tqdm.write("SIGTERM: stopping after this iteration, saved (send it again to kill now)")

    def __enter__(self) -> _StopOnSigterm:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


STAGE1_DIR = "stage1"  # the policy when stage 1 ended: the run's paired DPPO baseline
LOG_FIELDS = [
    "iteration", "stage", "epochs", "episodes", "success_rate", "return_mean", "nfe_mean", "nfe_std", "nfe_deterministic",
    "adaptor_stride_mean", "adaptor_std", "pg_loss", "v_loss", "explained_variance", "approx_kl", "clipfrac", "ratio",
    "adaptor_pg_loss", "adaptor_v_loss", "adaptor_kl", "adaptor_clipfrac", "adaptor_entropy", "adaptor_reward_mean", "env_adv_abs_mean",
    "stride_adv_corr", "minibatch", "adaptor_minibatch", "eval_success_rate", "eval_return_mean", "eval_nfe_mean", "transitions",
    "chunk_steps", "env_steps", "env_steps_total", "eval_s", "rollout_s", "update_s", "wall_s",
]  # fmt: skip
TIMING_FIELDS = ("eval_s", "rollout_s", "update_s", "wall_s")  # the columns that differ between two runs of one config
# TensorBoard tags as CleanRL names them: losses/… for the optimisation, charts/… for the run.
TB_TAGS = {
    "pg_loss": "losses/policy_loss", "v_loss": "losses/value_loss", "explained_variance": "losses/explained_variance",
    "approx_kl": "losses/approx_kl", "clipfrac": "losses/clipfrac", "ratio": "losses/ratio",
    "adaptor_pg_loss": "losses/adaptor_policy_loss", "adaptor_v_loss": "losses/adaptor_value_loss", "adaptor_kl": "losses/adaptor_approx_kl",
    "adaptor_clipfrac": "losses/adaptor_clipfrac", "adaptor_entropy": "losses/adaptor_entropy",
    "return_mean": "charts/episodic_return", "success_rate": "charts/success_rate", "nfe_mean": "charts/nfe",
    "eval_return_mean": "eval/episodic_return", "eval_success_rate": "eval/success_rate", "eval_nfe_mean": "eval/nfe",
}  # fmt: skip


def tb_tag(key: str) -> str:
    return TB_TAGS.get(key, f"charts/{key}")


@dataclass
class AdaptorBatch:
    """The adaptor's PPO targets for one iteration, one row per denoising transition."""

    adv: torch.Tensor  # GAE over the denoising steps of the eq. 5 reward
    ret: torch.Tensor  # value targets of the adaptor critic
    reward_mean: float  # mean eq. 5 reward per chain


@dataclass
class StageState:
    stage: int = 1
    stage2_iteration: int | None = None  # the first iteration of stage 2
    stage3_iteration: int | None = None
    switches: list[dict[str, Any]] = field(default_factory=list)
    warm_start: dict[str, Any] | None = None  # what the adaptor's warm start did (rl/warmstart.py), once done
    stopped: dict[str, Any] | None = None  # why the run ended before ``iterations`` (the NFE plateau), once it did


def next_stage(state: StageState, cfg: RLConfig, iteration: int, return_mean: float, nfe_mean: float) -> StageState:
    """Advance the stage after ``iteration`` given its rollout statistics (one-way switches).

    Stage 1 → 2 once the critic has warmed up and the mean episodic return exceeds ζ1, or once
    ``stage1_max_iterations`` iterations have run when that budget is set (never in DPPO mode);
    stage 2 → 3 once the mean NFE per action is below ζ2.
    """
    if cfg.mode == "dppo":
        return state
    done = iteration + 1
    if state.stage == 1:
        reached = done >= cfg.critic_warmup_iterations and return_mean > cfg.zeta1
        budget_spent = cfg.stage1_max_iterations is not None and done >= cfg.stage1_max_iterations
        if reached or budget_spent:
            switch: dict[str, Any] = {"iteration": done, "to": 2, "return_mean": return_mean, "zeta1": cfg.zeta1}
            if not reached:
                switch["reason"] = f"stage1_max_iterations = {cfg.stage1_max_iterations} reached below zeta1"
            state.stage, state.stage2_iteration = 2, done
            state.switches.append(switch)
    elif state.stage == 2 and nfe_mean < cfg.zeta2:
        state.stage, state.stage3_iteration = 3, done
        state.switches.append({"iteration": done, "to": 3, "nfe_mean": nfe_mean, "zeta2": cfg.zeta2})
    return state


def nfe_plateau(nfe: list[float], window: int, tol: float) -> dict[str, Any] | None:
    """Whether the rollout NFE of the iterations of stage 2 on (``nfe``, in order) has stopped
    moving: the mean of the last ``window`` is within ``tol`` of the mean of the ``window`` before
    it. Returns the two means when it is, None before ``2 * window`` iterations or while the NFE
    still falls or rises (an adaptor started at one step adds steps where they pay: a rise is
    learning too, not a plateau)."""
    if len(nfe) < 2 * window:
        return None
    before = sum(nfe[-2 * window : -window]) / window
    last = sum(nfe[-window:]) / window
    if abs(last - before) > tol:
        return None
    return {"nfe_mean_before": round(before, 4), "nfe_mean_last": round(last, 4), "window": window, "tol": tol}


def _logged_nfe_after_switch(log_path: Path) -> list[float]:
    """The rollout NFE of the logged iterations of stage 2 on: the plateau rule's history on resume."""
    with open(log_path, newline="") as f:
        return [float(r["nfe_mean"]) for r in csv.DictReader(f) if r.get("stage") and int(r["stage"]) >= 2]


def epochs_for(stage: int, cfg: RLConfig) -> int:
    return cfg.slow_epochs if stage == 3 else cfg.update_epochs


class Trainer:
    def __init__(
        self,
        cfg: RLConfig,
        base_checkpoint: str | Path,
        out: str | Path,
        command: list[str] | None = None,
        env_backend: str = "processes",
        ray_address: str | None = None,
    ):
        """``env_backend``: "processes" (multiprocessing workers on this machine) or "ray" (Ray
        actors: a local Ray, or the cluster at ``ray_address``). Where rollouts run is not part of
        the run's configuration: a run may resume on either."""
        if env_backend not in ("processes", "ray"):
            raise ValueError(f"env_backend must be 'processes' or 'ray', got {env_backend!r}")
        self.env_backend, self.ray_address = env_backend, ray_address
        self.rollouts_redone = 0
        self.cfg, self.out = cfg, Path(out)
        self.base_checkpoint = Path(base_checkpoint)
        self.command = command
        self.revision = git_revision()  # the code this process runs, whatever is committed while it trains
        torch.manual_seed(cfg.seed)
        src = load_checkpoint(self.base_checkpoint)
        if src.spec.task != cfg.task:
            raise ValueError(f"checkpoint {base_checkpoint} is a {src.spec.task} policy, the config is for {cfg.task}")
        if src.model.config.consistency:
            raise ValueError(f"checkpoint {base_checkpoint} is a consistency student; RL fine-tunes a diffusion policy (BC or DPPO)")
        spec = src.spec
        if cfg.mode == "d3p":
            self.policy = src.with_adaptor(cfg.adaptor_init_stride, cfg.adaptor_init_log_std)
        else:
            self.policy = DiffusionPolicy(spec, src.model.config, src.normalizer, src.schedule)
            self.policy.model.load_state_dict(src.model.state_dict())
        n = self.policy.schedule.num_levels
        self.critic = ObsCritic(spec.obs_dim, cfg.critic_hidden)
        self.adaptor_critic = (
            AdaptorCritic(spec.obs_dim, spec.horizon_steps, spec.action_dim, n, cfg.adaptor_critic_hidden)
            if self.policy.adaptor is not None
            else None
        )
        self.actor_opt = torch.optim.AdamW(self.policy.model.parameters(), lr=cfg.actor_lr, weight_decay=cfg.actor_weight_decay)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), lr=cfg.critic_lr, weight_decay=cfg.critic_weight_decay)
        self.adaptor_opt = None
        if self.policy.adaptor is not None and self.adaptor_critic is not None:
            params = list(self.policy.adaptor.parameters()) + list(self.adaptor_critic.parameters())
            self.adaptor_opt = torch.optim.AdamW(params, lr=cfg.adaptor_lr, weight_decay=cfg.adaptor_weight_decay)
        self.scaler = RunningRewardScaler(cfg.n_envs, cfg.gamma_env)
        self.stage = StageState()
        self.iteration = 0
        self.wall_s = 0.0
        self.env_steps = 0  # environment steps of every rollout so far
        # One entry per process that trained this run (a fresh start or a resume): the iteration it
        # started from, the code it ran and when, so a run continued over several sittings names
        # every revision that trained it, not only the last.
        self.sittings: list[dict[str, Any]] = []
        self.tables = (self.policy.schedule.level_timesteps(), self.policy.schedule.level_alpha_bars())
        self._stage1_obs: torch.Tensor | None = None  # the last stage-1 rollout's observations, for the warm start

    # --- persistence (resume.rl_state / restore_rl_state) --------------------------------------------
    def _parts(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in RL_PARTS}

    def _progress(self) -> RLProgress:
        return RLProgress(self.iteration, self.wall_s, self.env_steps, self.stage.__dict__, self.sittings)

    def _state(self, weights_sha256: str) -> dict[str, Any]:
        return rl_state(self.cfg, self._progress(), self._parts(), weights_sha256)

    def _resume(self) -> bool:
        progress = restore_rl_state(self.out, self.cfg, self.policy, self._parts())
        if progress is None:
            return False
        self.iteration, self.wall_s, self.env_steps = progress.iteration, progress.wall_s, progress.env_steps
        self.stage = StageState(**progress.stage)
        self.sittings = progress.sittings
        truncate_log(self.out / "log.csv", self.iteration)
        upgrade_log_header(self.out / "log.csv", LOG_FIELDS)  # logs begun before a column was added
        return True

    def _provenance(self, stage: str, note: str) -> dict[str, Any]:
        prov = provenance(self.command, self.wall_s, revision=self.revision)
        prov.update(
            {
                "stage": stage,
                "note": note,
                "iterations": self.iteration,
                "env_steps": self.env_steps,
                "env_steps_per_s": round(self.env_steps / self.wall_s, 1) if self.wall_s > 0 else None,
                "rl_config": self.cfg.to_dict(),
                "stages": self.stage.__dict__,
                "sittings": self.sittings,
                "base": {"checkpoint": str(self.base_checkpoint), **_manifest_provenance(self.base_checkpoint)},
                "parameters": {
                    "base": count_parameters(self.policy.model),
                    "adaptor": None if self.policy.adaptor is None else count_parameters(self.policy.adaptor),
                },
            }
        )
        return prov

    def save(self) -> None:
        """The checkpoint and the resume state as one save (``resume.save_with_state``)."""
        prov = self._provenance("d3p" if self.cfg.mode == "d3p" else "dppo", self._note())
        trained = self.policy.adaptor is not None and self.stage.stage >= 2
        save_with_state(self.out, self.policy, prov, trained, self._state)

    def save_stage1(self) -> None:
        """Keep the policy at the end of stage 1 in ``out/stage1``: DPPO with the fixed grid for the
        same iterations and samples, the paired fixed-step baseline of this run."""
        note = f"{self.cfg.task}: the D3P run's stage 1 (DPPO with {self.cfg.fixed_steps} fixed denoising steps) after {self.iteration} iterations"
        save_checkpoint(self.policy, self.out / STAGE1_DIR, provenance=self._provenance("dppo", note), adaptor_trained=False)

    def _note(self) -> str:
        task = self.cfg.task
        if self.cfg.mode == "dppo":
            return f"{task}: DPPO fine-tuned with {self.cfg.fixed_steps} fixed denoising steps ({self.iteration} iterations)"
        if self.stage.stage == 1:
            return f"{task}: D3P run in stage 1 (DPPO warm-up with {self.cfg.fixed_steps} steps; adaptor not trained yet) after {self.iteration} iterations"
        return f"{task}: D3P (base policy + trained stride adaptor), stage {self.stage.stage} after {self.iteration} iterations"

    # --- the loop ---------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        torch.set_num_threads(cfg.threads)
        resumed = self._resume()
        if resumed:
            print(f"resuming from iteration {self.iteration} (stage {self.stage.stage})", flush=True)
        if self.stage.stopped and not self._still_stopped():
            print(
                f"the NFE plateau at iteration {self.stage.stopped['iteration']} does not hold under this config; training on", flush=True
            )
            self.stage.stopped = None
        if self.iteration >= cfg.iterations or self.stage.stopped:
            return {"iterations": self.iteration, "resumed": resumed, "stage": self.stage.stage, "stopped": self.stage.stopped}
        self.out.mkdir(parents=True, exist_ok=True)
        started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
        self.sittings.append({"from_iteration": self.iteration, "git_revision": self.revision, "started": started})
        (self.out / "rl_config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        tb = _tensorboard(self.out / "tb")
        log_path = self.out / "log.csv"
        new_log = not resumed or not log_path.exists()  # no saved state: the run starts over, so does its log
        with _StopOnSigterm() as stop, self._envs() as vec, open(log_path, "w" if new_log else "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=LOG_FIELDS, lineterminator="\n")
            if new_log:
                writer.writeheader()
            bar = tqdm(total=cfg.iterations, initial=self.iteration, desc=f"{cfg.mode} {cfg.task}", unit="it")
            nfe_after_switch = _logged_nfe_after_switch(log_path) if resumed and not new_log else []
            while self.iteration < cfg.iterations:
                t0 = time.time()
                row = self.iteration_step(vec)
                self.wall_s += time.time() - t0
                row["wall_s"] = round(self.wall_s, 1)
                writer.writerow(row)
                f.flush()
                if tb is not None:
                    for k, v in row.items():
                        if k != "iteration" and v != "" and v is not None:
                            tb.add_scalar(tb_tag(k), float(v), row["iteration"])
                    tb.add_scalar("charts/SPS", row["env_steps"] / max(row["rollout_s"] + row["update_s"], 1e-9), row["iteration"])
                    tb.flush()
                self.iteration += 1
                if row["stage"] == 1 and self.stage.stage == 2:
                    self.save_stage1()
                bar.update(1)
                bar.set_postfix(
                    stage=row["stage"], succ=f"{row['success_rate']:.2f}", ret=f"{row['return_mean']:.0f}", nfe=f"{row['nfe_mean']:.2f}"
                )
                if row["stage"] >= 2 and cfg.nfe_plateau_window is not None:
                    nfe_after_switch.append(float(row["nfe_mean"]))
                    plateau = nfe_plateau(nfe_after_switch, cfg.nfe_plateau_window, cfg.nfe_plateau_tol)
                    if plateau is not None:
                        self.stage.stopped = {"iteration": self.iteration, "reason": "rollout NFE plateau", **plateau}
                        tqdm.write(f"iteration {row['iteration']}: the rollout NFE has stopped moving ({plateau}); stopping")
                if self.iteration % cfg.save_every == 0 or self.iteration == cfg.iterations or self.stage.stopped or stop.requested:
                    self.save()
                if self.stage.stopped or stop.requested:
                    break
            bar.close()
        if tb is not None:
            tb.close()
        return {
            "iterations": self.iteration,
            "resumed": resumed,
            "stage": self.stage.stage,
            "switches": self.stage.switches,
            "stopped": self.stage.stopped,
            "wall_s": self.wall_s,
            "rollouts_redone": self.rollouts_redone,
            "interrupted": stop.requested,  # by SIGTERM, saved at this iteration: rerun the command to go on
        }

    def _still_stopped(self) -> bool:
        """A run stopped at the NFE plateau stays stopped when resumed, unless the plateau rule it is
        resumed with (no window, a smaller tolerance) does not hold on the logged iterations."""
        window = self.cfg.nfe_plateau_window
        log = self.out / "log.csv"
        return (
            window is not None and log.exists() and nfe_plateau(_logged_nfe_after_switch(log), window, self.cfg.nfe_plateau_tol) is not None
        )

    def _envs(self) -> VecEnv | RayVecEnv:
        cfg = self.cfg
        if self.env_backend == "ray":
            return RayVecEnv(cfg.task, cfg.n_envs, cfg.env_workers, address=self.ray_address)
        return VecEnv(cfg.task, cfg.n_envs, cfg.env_workers)

    def _redone_on_lost_worker(self, vec: VecEnv | RayVecEnv, run: Any, what: str) -> Any:
        """``run()``, redone from its start if an environment worker dies: the workers are
        replaced and ``run`` starts over with the same seeds and noise (nothing of the broken try is
        used), up to ``MAX_REDOS`` times."""
        attempt = 0
        while True:
            try:
                return run()
            except EnvWorkerLost as e:
                attempt += 1
                if attempt > MAX_REDOS:
                    raise
                self.rollouts_redone += 1
                tqdm.write(f"iteration {self.iteration}: {e}; replacing the environment workers and redoing the {what}")
                vec.restart()

    def _collect(self, vec: VecEnv | RayVecEnv, adaptive: bool) -> Rollout:
        """This iteration's rollout (redone whole if an environment worker dies)."""
        cfg, it = self.cfg, self.iteration

        def run() -> Rollout:
            gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + it)
            return collect(vec, self.policy, cfg, it, adaptive, self.adaptor_critic, gen)

        return self._redone_on_lost_worker(vec, run, "rollout")

    def evaluate_served(self, vec: VecEnv | RayVecEnv, adaptive: bool) -> dict[str, float]:
        """The policy as the server runs it (η = 0; the adaptor's mean stride once ``adaptive``,
        else c fixed steps) for ``eval_episodes_per_env`` episodes per env from the fixed seeds
        ``eval_seed_base + …``, with fixed initial noise: a number comparable across iterations.
        → eval_success_rate, eval_return_mean, eval_nfe_mean, eval_s."""
        cfg = self.cfg
        sampler = "d3p" if adaptive else f"fixed:{cfg.fixed_steps}"
        chunk_steps = episode_chunk_steps(cfg.horizon, cfg.task, self.policy.spec.act_steps)

        def run() -> dict[str, float]:
            t0 = time.time()
            gen = torch.Generator().manual_seed(cfg.eval_seed_base)
            success, returns, nfe = [], [], []
            for ep in range(cfg.eval_episodes_per_env):
                obs = vec.reset(cfg.eval_seed_base + ep * cfg.n_envs + np.arange(cfg.n_envs))
                ret, succ = np.zeros(cfg.n_envs), np.zeros(cfg.n_envs, bool)
                for n_exec in chunk_steps:
                    actions, chain = self.policy.sample(obs, sampler, generator=gen)
                    obs, rew, s = vec.step(actions[:, :n_exec])
                    ret, succ = ret + rew, succ | s
                    nfe.append(chain.nfe.numpy())
                success.append(succ)
                returns.append(ret)
            return {
                "eval_success_rate": float(np.concatenate(success).mean()),
                "eval_return_mean": float(np.concatenate(returns).mean()),
                "eval_nfe_mean": float(np.concatenate(nfe).mean()),
                "eval_s": round(time.time() - t0, 2),
            }

        return self._redone_on_lost_worker(vec, run, "evaluation")

    def iteration_step(self, vec: VecEnv | RayVecEnv) -> dict[str, Any]:
        cfg = self.cfg
        it = self.iteration
        stage = self.stage.stage
        adaptive = stage >= 2
        self.policy.model.eval()
        evaluation: dict[str, Any] = {}
        if adaptive and cfg.adaptor_warm_start_nfe is not None and self.stage.warm_start is None:
            self.warm_start(vec)
        if cfg.eval_every is not None and it % cfg.eval_every == 0:
            evaluation = self.evaluate_served(vec, adaptive)
        ro = self._collect(vec, adaptive)
        if not adaptive and cfg.adaptor_warm_start_nfe is not None:
            self._stage1_obs = ro.obs.reshape(-1, ro.obs.shape[-1])
        t1 = time.time()
        epochs = epochs_for(stage, cfg)
        stats = self.update(ro, stage, epochs, np.random.default_rng(cfg.seed * 7_919 + it))
        returns = np.array([e["return"] for e in ro.episodes])
        succ = np.array([e["success"] for e in ro.episodes])
        row: dict[str, Any] = {
            "iteration": it,
            "stage": stage,
            "epochs": epochs,
            "episodes": len(ro.episodes),
            "success_rate": float(succ.mean()),
            "return_mean": float(returns.mean()),
            "nfe_mean": float(ro.nfe.mean()),
            "nfe_std": float(ro.nfe.std()),
            "nfe_deterministic": self.deterministic_nfe(ro) if self.policy.adaptor is not None else float(cfg.fixed_steps),
            "transitions": len(ro.transitions),
            "chunk_steps": int(ro.rewards.size),
            "env_steps": ro.env_steps,
            "env_steps_total": self.env_steps + ro.env_steps,  # counted into self.env_steps below
            "rollout_s": round(ro.wall_s, 2),
            "update_s": round(time.time() - t1, 2),
            **stats,
            **evaluation,
        }
        self.env_steps += ro.env_steps
        self.stage = next_stage(self.stage, cfg, it, row["return_mean"], row["nfe_mean"])
        if self.stage.stage != stage:
            tqdm.write(f"iteration {it}: stage {stage} → {self.stage.stage} ({self.stage.switches[-1]})")
        return row

    def warm_start(self, vec: VecEnv | RayVecEnv) -> None:
        """Fit the adaptor's mean to the steps each state needs (rl/warmstart.py) on the last
        stage-1 rollout's observations; a run resumed at the switch rolls the fixed sampler out
        once for them, and counts those env steps."""
        cfg = self.cfg
        assert cfg.adaptor_warm_start_nfe is not None
        extra_steps = 0
        obs = self._stage1_obs
        if obs is None:
            ro = self._collect(vec, adaptive=False)
            obs, extra_steps = ro.obs.reshape(-1, ro.obs.shape[-1]), ro.env_steps
            self.env_steps += extra_steps
        t0 = time.time()
        ws = warm_start_adaptor(
            self.policy,
            obs,
            cfg.adaptor_warm_start_nfe,
            cfg.adaptor_warm_start_observations,
            cfg.adaptor_warm_start_draws,
            seed=cfg.seed * 1_000_003 + 999_983,
        )
        record = {"iteration": self.iteration, "env_steps": extra_steps, "wall_s": round(time.time() - t0, 1), **ws.to_dict()}
        self.stage.warm_start = record
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "warm_start.json").write_text(json.dumps(record, indent=2) + "\n")
        tqdm.write(
            f"adaptor warm start: steps needed {ws.steps_histogram} (mean {ws.steps_mean}, tau {ws.tau}); "
            f"fitted NFE {ws.nfe_after}, agreement {ws.fit_agreement}"
        )

    @torch.no_grad()
    def deterministic_nfe(self, ro: Rollout) -> float:
        """Mean NFE the adaptor gives at inference (k = mean, η = 0) on this iteration's observations."""
        assert self.policy.adaptor is not None
        obs = ro.obs.reshape(-1, ro.obs.shape[-1])
        chain = sample_chain(
            self.policy.model, self.policy.schedule, obs, AdaptorStrides(self.policy.adaptor), generator=torch.Generator().manual_seed(0)
        )
        return float(chain.nfe.float().mean())

    # --- updates ----------------------------------------------------------------------------------
    def update(self, ro: Rollout, stage: int, epochs: int, rng: np.random.Generator) -> dict[str, Any]:
        """``epochs`` passes over this iteration's transitions: DPPO on the base policy and its critic
        in minibatches of denoising transitions (flat over env step and chain position, as DPPO's
        code draws them), then, in stages 2 and 3, PPO on the adaptor and its critic."""
        cfg = self.cfg
        t = ro.transitions
        s_len, n_env = ro.rewards.shape
        values, last_values = rollout_values(self.critic, ro)
        rewards = self.scaler(ro.rewards, ro.firsts) if cfg.reward_scale_running else ro.rewards
        adv, ret = rollout_gae(rewards, values, last_values, ro.dones, cfg.gamma_env, cfg.gae_lambda, cfg.bootstrap_at_horizon)
        # How much of the return the critic explained before this update (CleanRL's diagnostic).
        var_ret = float(np.var(ret))
        explained = float("nan") if var_ret == 0 else 1.0 - float(np.var(ret - values)) / var_ret

        flat = t.step * n_env + t.env
        obs_t = ro.obs.reshape(-1, ro.obs.shape[-1])[flat]
        env_adv = torch.as_tensor(adv.reshape(-1), dtype=torch.float32)[flat]
        ret_t = torch.as_tensor(ret.reshape(-1), dtype=torch.float32)[flat]
        discount = denoise_discount(t.length, t.pos, cfg.gamma_denoise).float()
        clip = clip_coefficient(t.level_from.float(), self.policy.schedule.num_levels, cfg.clip_base, cfg.clip_coef, cfg.clip_rate)
        train_actor = cfg.train_base and self.iteration >= cfg.critic_warmup_iterations and not (cfg.hold_base_in_stage2 and stage >= 2)
        minibatch = cfg.minibatch_size(cfg.batch_size, s_len * n_env)

        adaptor = None
        if stage >= 2 and self.policy.adaptor is not None:
            adaptor_adv = adv
            if cfg.adaptor_env_lambda is not None and cfg.adaptor_env_lambda != cfg.gae_lambda:
                adaptor_adv, _ = rollout_gae(
                    rewards, values, last_values, ro.dones, cfg.gamma_env, cfg.adaptor_env_lambda, cfg.bootstrap_at_horizon
                )
            adaptor = self._adaptor_targets(ro, adaptor_adv)
        train_adaptor_policy = (
            stage >= 2
            and self.stage.stage2_iteration is not None
            and self.iteration >= self.stage.stage2_iteration + cfg.adaptor_critic_warmup_iterations
        )
        adaptor_minibatch = cfg.minibatch_size(cfg.adaptor_batch_size, s_len * n_env)

        acc: dict[str, list[float]] = {}
        self.policy.model.train()
        for _ in range(epochs):
            for idx in _minibatches(len(t), minibatch, rng):
                v_loss = 0.5 * ((self.critic(obs_t[idx]) - ret_t[idx]) ** 2).mean()
                self.actor_opt.zero_grad()
                self.critic_opt.zero_grad()
                if train_actor:
                    logp = transition_log_prob(
                        self.policy, self.tables, obs_t[idx], t.x_from[idx], t.x_to[idx], t.level_from[idx], t.level_to[idx], cfg
                    )
                    pg, st = dppo_policy_loss(logp, t.logp[idx], env_adv[idx], discount[idx], clip[idx])
                    (pg + cfg.vf_coef * v_loss).backward()
                    torch.nn.utils.clip_grad_norm_(self.policy.model.parameters(), cfg.max_grad_norm)
                    self.actor_opt.step()
                    _append(acc, pg_loss=st.pg_loss, approx_kl=st.approx_kl, clipfrac=st.clipfrac, ratio=st.ratio)
                else:  # the critic's warm-up: the policy is not evaluated
                    (cfg.vf_coef * v_loss).backward()
                self.critic_opt.step()
                _append(acc, v_loss=v_loss.item())
            if adaptor is not None:
                self._adaptor_epoch(ro, obs_t, adaptor, adaptor_minibatch, train_adaptor_policy, rng, acc)
        self.policy.model.eval()
        out: dict[str, Any] = {k: float(np.mean(v)) for k, v in acc.items()}
        out.update(env_adv_abs_mean=float(np.abs(adv).mean()), explained_variance=explained, minibatch=minibatch)
        if adaptor is not None:
            out["adaptor_reward_mean"] = adaptor.reward_mean
            out["adaptor_minibatch"] = adaptor_minibatch
            out["stride_adv_corr"] = _corr(t.stride, adaptor.adv)
        if self.policy.adaptor is not None:
            out["adaptor_std"] = float(self.policy.adaptor.log_std.detach().exp())
            if ro.adaptive:
                out["adaptor_stride_mean"] = float(t.stride.mean())
        return out

    def _adaptor_targets(self, ro: Rollout, env_adv: np.ndarray) -> AdaptorBatch:
        """The adaptor's reward (eq. 5) at each chain's last transition, then GAE over the denoising
        steps of each env in time order; an episode's end is terminal, and with ``adaptor_credit =
        "chain"`` every chain's end is."""
        cfg = self.cfg
        t = ro.transitions
        s_idx, e_idx = t.step.numpy(), t.env.numpy()
        last = (t.pos == t.length - 1).numpy()
        r_chain = adaptor_reward(
            env_adv[s_idx, e_idx], ro.episode_success[s_idx, e_idx], ro.nfe[s_idx, e_idx], cfg.alpha, cfg.beta, cfg.gamma_s
        )
        reward = np.where(last, r_chain, 0.0)
        done = last if cfg.adaptor_credit == "chain" else last & ro.dones[s_idx, e_idx]
        order = np.lexsort((t.pos.numpy(), s_idx, e_idx))  # env, then step, then position
        v = t.value_stride.numpy().astype(np.float64)[order]
        d = done[order]
        nv = np.concatenate([v[1:], [0.0]])
        adv, ret = gae(reward[order], v, nv, d, cfg.adaptor_gamma, cfg.adaptor_lambda)
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        return AdaptorBatch(
            adv=torch.as_tensor(adv[inv], dtype=torch.float32),
            ret=torch.as_tensor(ret[inv], dtype=torch.float32),
            reward_mean=float(r_chain[last].mean()) if last.any() else 0.0,
        )

    def _adaptor_epoch(
        self,
        ro: Rollout,
        obs_t: torch.Tensor,
        batch: AdaptorBatch,
        minibatch: int,
        train_policy: bool,
        rng: np.random.Generator,
        acc: dict[str, list[float]],
    ) -> None:
        """One pass of PPO on the adaptor (clipped surrogate + entropy bonus) and its critic; during
        the critic's warm-up only the critic learns."""
        cfg = self.cfg
        t = ro.transitions
        assert self.policy.adaptor is not None and self.adaptor_critic is not None and self.adaptor_opt is not None
        for idx in _minibatches(len(t), minibatch, rng):
            v_loss = ((self.adaptor_critic(obs_t[idx], t.x_from[idx], t.level_from[idx]) - batch.ret[idx]) ** 2).mean()
            loss = cfg.adaptor_vf_coef * v_loss
            if train_policy:
                dist = self.policy.adaptor.stride_distribution(obs_t[idx], t.x_from[idx], t.level_from[idx])
                pg, st = clipped_pg_loss(dist.log_prob(t.stride[idx]), t.logp_stride[idx], normalize(batch.adv[idx]), cfg.adaptor_clip)
                ent = dist.entropy().mean()
                loss = loss + pg - cfg.adaptor_ent_coef * ent
                _append(acc, adaptor_pg_loss=st.pg_loss, adaptor_kl=st.approx_kl, adaptor_clipfrac=st.clipfrac, adaptor_entropy=ent.item())
            self.adaptor_opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for g in self.adaptor_opt.param_groups for p in g["params"]], cfg.adaptor_max_grad_norm)
            self.adaptor_opt.step()
            _append(acc, adaptor_v_loss=v_loss.item())


@torch.no_grad()
def rollout_values(critic: torch.nn.Module, ro: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """The env critic's V of each (chunk step, env) observation and of the observation after it."""
    shape, dim = ro.rewards.shape, ro.obs.shape[-1]
    values = critic(ro.obs.reshape(-1, dim)).reshape(shape).numpy()
    return values, critic(ro.next_obs.reshape(-1, dim)).reshape(shape).numpy()


def _append(acc: dict[str, list[float]], **values: float) -> None:
    for k, v in values.items():
        acc.setdefault(k, []).append(v)


def _corr(a: torch.Tensor, b: torch.Tensor) -> float:
    """Pearson correlation of two (M,) tensors; NaN when either is constant."""
    a, b = a.double() - a.double().mean(), b.double() - b.double().mean()
    den = float(a.norm() * b.norm())
    return float("nan") if den == 0 else float((a * b).sum()) / den


def _minibatches(m: int, size: int, rng: np.random.Generator) -> list[torch.Tensor]:
    perm = torch.from_numpy(rng.permutation(m))
    n = max(1, m // size)
    return [perm[i * size : (i + 1) * size] if i < n - 1 else perm[i * size :] for i in range(n)]


def _tensorboard(path: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a dependency of d3p-training; stay usable without it
        return None
    return SummaryWriter(str(path))


def _manifest_provenance(checkpoint: Path) -> dict[str, Any]:

    m = read_manifest(checkpoint)
    p = m.get("provenance", {})
    return {"sha256": m["weights"]["sha256"], "stage": p.get("stage"), "command": p.get("command")}


__all__ = ["LOG_FIELDS", "StageState", "Trainer", "epochs_for", "next_stage"]
