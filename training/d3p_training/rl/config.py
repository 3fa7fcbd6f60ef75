"""Every number of the RL stages, named: DPPO for the base policy, PPO for the adaptor, the stages.

Defaults are the paper's (appendix tables "Shared hyperparameters of D3P" and "Task-specific
hyperparameters") except the scale of a rollout, which is sized for 2 CPU cores: the paper runs
40 envs × 400 chunk steps (16,000) per iteration on 45 cores; here 16 envs × 2 episodes (2,400 on
Lift and Can, 3,200 on Square). The minibatch sizes are the paper's, stated for its rollout and
shrunk in proportion to a smaller one (``batch_reference_chunk_steps``), so an epoch makes the
paper's number of updates (16 for the base at c = 10, NFE/2.5 for the adaptor) at any scale, as
DPPO's code does (it draws minibatches of denoising transitions, flat over env step and chain
position). The same code runs the paper's scale by changing ``n_envs``,
``episodes_per_iteration`` and ``env_workers``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Any, Literal

Mode = Literal["d3p", "dppo"]


@dataclass
class RLConfig:
    task: str  # the task, and with it the preset (PRESETS) that gives the other defaults
    mode: Mode = "d3p"  # "dppo": the fixed-step baseline (stage 1 for the whole run)
    iterations: int = 60  # total iterations (rollout + updates) over all stages
    seed: int = 0  # training seed: initial critics, minibatch order, rollout noise

    # --- rollouts -------------------------------------------------------------------------------
    n_envs: int = 16  # environments stepped in parallel (paper: 40)
    env_workers: int = 2  # processes holding them (one env per process is not required)
    episodes_per_iteration: int = 2  # per env; every episode runs to the task's horizon
    env_seed_base: int = 10_000_000  # training episodes never reuse demonstration or evaluation seeds
    horizon: int | None = None  # env steps per episode; None = the task's (300 Lift/Can, 400 Square)

    # --- base policy: DPPO ------------------------------------------------------------------------
    fixed_steps: int = 10  # c: the stage-1 (and baseline) number of denoising steps
    # False: the base policy stays as loaded and only the critics and the adaptor learn (not the
    # paper's: an adaptor fitted to a fixed base, which isolates what the adaptor learns).
    train_base: bool = True
    # True: the base trains (DPPO) in stage 1 only and is held from stage 2 on, while the adaptor
    # learns where its steps matter (ours: with the base trained jointly, DPPO makes few steps
    # enough everywhere and leaves the adaptor nothing to allocate; docs/training.md).
    hold_base_in_stage2: bool = False
    gamma_env: float = 0.999  # γ_ENV, per chunk step
    gae_lambda: float = 0.95  # GAE λ over chunk steps
    gamma_denoise: float = 0.99  # γ_DENOISE: a transition's advantage × γ^(steps left in its chain)
    eta: float = 1.0  # DDIM η in rollouts (0 at inference)
    std_min: float = 0.1  # floor on the transition std, for sampling and likelihoods
    logprob_clamp: tuple[float, float] = (-5.0, 2.0)  # per-element log-density clamp (DPPO)
    clip_base: float = 0.001  # ε_base: clip at the noisiest transition
    clip_coef: float = 0.01  # ε_coef: clip at the last transition
    clip_rate: float = 3.0  # ε_rate: exponential interpolation between them (paper eq. 12)
    actor_lr: float = 1e-4  # AdamW learning rate of the base policy
    actor_weight_decay: float = 0.0  # AdamW weight decay of the base policy
    critic_lr: float = 1e-3  # AdamW learning rate of the critic V(o)
    critic_weight_decay: float = 0.0  # AdamW weight decay of the critic
    vf_coef: float = 0.5  # weight of the critic loss
    max_grad_norm: float = 10.0  # gradient-norm clip of the base policy and its critic
    update_epochs: int = 10  # e
    batch_size: int = 10_000  # denoising transitions per minibatch for the reference rollout (paper: 10000)
    reward_scale_running: bool = True  # divide rewards by the running std of the discounted return (DPPO)
    critic_warmup_iterations: int = 2  # first iterations update only the critic
    critic_hidden: tuple[int, ...] = (256, 256, 256)  # hidden widths of the critic MLP
    # The rollout (chunk steps, envs × steps) the two batch sizes are stated for: the paper's 40 × 400.
    # A rollout of S chunk steps uses batch × S / reference; None uses the batch sizes as given.
    batch_reference_chunk_steps: int | None = 16_000
    bootstrap_at_horizon: bool = False  # False: the horizon ends the return (it counts steps in success)

    # --- adaptor: PPO -----------------------------------------------------------------------------
    adaptor_lr: float = 1e-4  # AdamW learning rate of the adaptor and its critic
    adaptor_weight_decay: float = 1e-3  # AdamW weight decay of the adaptor
    adaptor_gamma: float = 0.99  # GAE over denoising steps
    adaptor_lambda: float = 0.95  # GAE λ over denoising steps
    # Where the adaptor's GAE stops. "episode": at an episode's end, so a chain's reward also flows
    # back into the strides of the chains before it (the denoising steps of an episode as one
    # sequence). "chain": at every chain's end, so a stride is credited only with the reward of the
    # chain it shortened; Â in eq. 5 already carries the environment's future.
    adaptor_credit: Literal["episode", "chain"] = "episode"
    # The GAE λ of the environment advantage Â in eq. 5. None: the base's (``gae_lambda``). Smaller
    # values give the adaptor a lower-variance Â that leans on the critic: at λ = 0 a chunk's Â is
    # its one-step TD error, which does not carry the outcome of later chunks it could not change.
    adaptor_env_lambda: float | None = None
    adaptor_clip: float = 0.01  # PPO clip ε of the adaptor
    adaptor_ent_coef: float = 0.01  # entropy bonus of the stride distribution
    adaptor_vf_coef: float = 1.0  # weight of the adaptor critic loss
    adaptor_max_grad_norm: float = 10.0  # gradient-norm clip of the adaptor and its critic
    adaptor_batch_size: int = 40_000  # adaptor transitions per minibatch for the reference rollout (paper: 40000)
    adaptor_critic_hidden: tuple[int, ...] = (128, 128)  # hidden widths of the adaptor critic MLP
    adaptor_critic_warmup_iterations: int = 1  # first stage-2 iterations update only its critic
    adaptor_init_log_std: float = -1.0  # exploration over strides when stage 2 starts
    adaptor_init_stride: float = 1.5  # initial mean stride; anywhere in [1, 2) starts at NFE = c = N
    gamma_s: float = 0.95  # γ_s: per-denoising-step discount of the adaptor reward (eq. 5)
    # Ours, not the paper's (rl/warmstart.py): when stage 2 starts, fit the adaptor's mean to the
    # steps each state of the last stage-1 rollout needs for its K-step action to land within τ of
    # the N-step one, τ set so the mean is this NFE budget. None: the paper's constant initial stride.
    adaptor_warm_start_nfe: float | None = None
    adaptor_warm_start_observations: int = 2048  # observations it reads (a random subset of the rollout's)
    adaptor_warm_start_draws: int = 4  # initial noises per observation
    alpha: float = 1.0  # weight of the advantage term of eq. 5
    beta: float = 0.2  # weight of the success term of eq. 5

    # --- stages -----------------------------------------------------------------------------------
    zeta1: float = 100.0  # stage 1 → 2 when the mean episodic return exceeds it
    zeta2: float = 4.0  # stage 2 → 3 when the mean NFE per action falls below it
    slow_epochs: int = 3  # e_slow: update epochs in stage 3 (the paper does not give it)
    # Compute budget for stage 1: after this many iterations stage 2 starts even if the return has
    # not reached ζ1 (None: the paper's rule only). For runs far below the paper's samples per
    # iteration, where DPPO alone does not lift the return to ζ1 within the hour.
    stage1_max_iterations: int | None = None
    # Stop a D3P run once its rollout NFE has stopped moving (ours: the paper trains a fixed
    # budget): after an iteration of stage 2 or 3, when the mean rollout NFE over its last
    # ``nfe_plateau_window`` iterations is within ``nfe_plateau_tol`` of the mean over the window
    # before, in either direction. ``iterations`` stays the cap. None: run all ``iterations``.
    nfe_plateau_window: int | None = None
    nfe_plateau_tol: float = 0.05  # how far the last window's mean NFE may move and still count as a plateau

    # --- evaluation during training ---------------------------------------------------------------
    # Every ``eval_every`` iterations (iteration 0 first), before that iteration's rollout, the
    # policy also runs as it is served: η = 0 and, once the adaptor trains, its mean stride, for
    # ``eval_episodes_per_env`` episodes in each env from fixed seeds (the same initial states every
    # time). The log then shows the inference-time success beside the rollout's (η = 1). Nothing of
    # it is trained on, and it draws from none of the training random streams.
    eval_every: int | None = 10  # iterations between served-policy evaluations; None: never
    eval_episodes_per_env: int = 2  # served-policy episodes per env at each evaluation
    eval_seed_base: int = 20_000_000  # apart from training, demonstration and evaluation seeds

    # --- bookkeeping ------------------------------------------------------------------------------
    save_every: int = 5  # iterations between checkpoints
    threads: int = 2  # torch threads of the learner

    def __post_init__(self) -> None:
        if self.mode not in ("d3p", "dppo"):
            raise ValueError(f"mode must be 'd3p' or 'dppo', got {self.mode!r}")
        if self.adaptor_env_lambda is not None and not 0.0 <= self.adaptor_env_lambda <= 1.0:
            raise ValueError(f"adaptor_env_lambda must be in [0, 1] or null, got {self.adaptor_env_lambda}")
        if self.adaptor_warm_start_nfe is not None:
            if self.mode != "d3p":
                raise ValueError("adaptor_warm_start_nfe needs mode d3p: a DPPO run has no adaptor")
            if self.adaptor_warm_start_nfe < 1:
                raise ValueError(f"adaptor_warm_start_nfe is a mean NFE, at least 1; got {self.adaptor_warm_start_nfe}")
        if self.adaptor_credit not in ("episode", "chain"):
            raise ValueError(f"adaptor_credit must be 'episode' or 'chain', got {self.adaptor_credit!r}")
        for name in (
            "iterations",
            "n_envs",
            "env_workers",
            "episodes_per_iteration",
            "update_epochs",
            "batch_size",
            "adaptor_batch_size",
            "fixed_steps",
            "eval_episodes_per_env",
            "adaptor_warm_start_observations",
            "adaptor_warm_start_draws",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.batch_reference_chunk_steps is not None and self.batch_reference_chunk_steps < 1:
            raise ValueError(f"batch_reference_chunk_steps must be >= 1 or null, got {self.batch_reference_chunk_steps}")
        if self.eval_every is not None and self.eval_every < 1:
            raise ValueError(f"eval_every must be >= 1 or null, got {self.eval_every}")
        if self.stage1_max_iterations is not None and self.stage1_max_iterations < 1:
            raise ValueError(f"stage1_max_iterations must be >= 1 or null, got {self.stage1_max_iterations}")
        if self.nfe_plateau_window is not None:
            if self.mode != "d3p":
                raise ValueError("nfe_plateau_window needs mode d3p: a DPPO run's NFE is fixed")
            if self.nfe_plateau_window < 1:
                raise ValueError(f"nfe_plateau_window must be >= 1 or null, got {self.nfe_plateau_window}")
        if self.nfe_plateau_tol < 0:
            raise ValueError(f"nfe_plateau_tol must be >= 0, got {self.nfe_plateau_tol}")
        if self.env_workers > self.n_envs:
            raise ValueError(f"env_workers ({self.env_workers}) cannot exceed n_envs ({self.n_envs})")
        if not 0 < self.clip_base <= self.clip_coef:
            raise ValueError("need 0 < clip_base <= clip_coef")
        self.logprob_clamp = tuple(self.logprob_clamp)  # type: ignore[assignment]
        self.critic_hidden = tuple(self.critic_hidden)
        self.adaptor_critic_hidden = tuple(self.adaptor_critic_hidden)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RLConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown RL config fields: {unknown}")
        return cls(**d)

    def minibatch_size(self, batch: int, chunk_steps: int) -> int:
        """The minibatch for a rollout of ``chunk_steps``: ``batch`` shrunk in proportion to the reference."""
        if self.batch_reference_chunk_steps is None:
            return batch
        return max(1, round(batch * chunk_steps / self.batch_reference_chunk_steps))


# Fields a resumed run may change: how long it runs and what it measures, not how it learns.
RESUMABLE_FIELDS = (
    "iterations",
    "stage1_max_iterations",
    "eval_every",
    "eval_episodes_per_env",
    "eval_seed_base",
    "nfe_plateau_window",
    "nfe_plateau_tol",
)


# Per-task values of the paper's "Task-specific hyperparameters" table (update epochs, adaptor
# learning rate, ζ2, β), except ζ1. The paper's ζ1 (Lift 100, Can 170, Square 210) is on its own
# policies' return scale; a return here counts the env steps spent in success, so it depends on how
# fast this project's scripted experts, and the policies cloned from them, finish a task. ζ1 is
# calibrated to that: 0.8 × the expert's mean return (horizon − first success step, from the
# demonstration stats in results/collect/), the return of a policy as fast as the expert that
# succeeds 80% of the time. A base that already earns it skips stage 1 after the critic's warm-up,
# as the paper allows.
ZETA1_PAPER = {"lift": 100.0, "can": 170.0, "square": 210.0}
PRESETS: dict[str, dict[str, Any]] = {
    "lift": {"update_epochs": 10, "adaptor_lr": 1e-4, "zeta1": 187.0, "zeta2": 4.0, "beta": 0.2},  # expert return 234
    "can": {"update_epochs": 10, "adaptor_lr": 1e-4, "zeta1": 106.0, "zeta2": 4.0, "beta": 0.2},  # expert return 133
    "square": {"update_epochs": 10, "adaptor_lr": 1e-4, "zeta1": 187.0, "zeta2": 5.0, "beta": 0.06},  # expert return 233
    # The controlled task (d3p_sim.gate), not in the paper: the shared defaults, ζ1 by the same rule.
    "gate": {"update_epochs": 10, "adaptor_lr": 1e-4, "zeta1": 30.0, "zeta2": 4.0, "beta": 0.2},  # expert return 37.6
}


def preset(task: str, **overrides: Any) -> RLConfig:
    """The config of a task: the paper's per-task numbers (ζ1 calibrated, see PRESETS), then ``overrides``."""
    if task not in PRESETS:
        raise ValueError(f"no RL preset for task {task!r}; presets: {', '.join(PRESETS)}")
    return RLConfig(task=task, **{**PRESETS[task], **overrides})
