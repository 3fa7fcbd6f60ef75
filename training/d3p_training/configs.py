"""The configuration of every ``d3p-train`` command, one dataclass each (RL's is ``rl.config``).

The command line is generated from these classes (``cli.py``, with tyro): a field is a flag
(``num_demos`` → ``--num-demos``), its docstring is the flag's help, its default the flag's
default. The library API takes the same objects, so ``train_bc(BCConfig(...))`` and
``d3p-train bc ...`` are one thing. This module imports neither torch nor the simulator: the
command line is built (and ``--help`` answered) before either loads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from .rl.config import RLConfig

GraspYaw = Literal["home", "current"]  # Square's two grasps (experts.ExpertConfig)
DemoStyle = Literal["scripted", "human"]  # how the demonstrations are made (experts.ExpertConfig.style)
HumanIdle = Literal["recorded", "executed"]  # where style "human" puts its pauses (experts.ExpertConfig.idle)
# The command line that made a result, recorded in its provenance; not a flag.
Command = Annotated[list[str], tyro.conf.Suppress]

EVAL_SEED_BASE = 100_000  # far from the demonstration seeds, so evaluation states are unseen
CRITICALITY_SEED_BASE = 300_000  # apart from evaluation's (100,000) and training's


def check_task(task: str) -> None:
    """Refuse a task the simulator does not have, naming the ones it has."""
    from d3p_sim import TASKS

    if task not in TASKS:
        raise ValueError(f"task {task!r} is not one of {', '.join(sorted(TASKS))}")


def check_style(task: str, style: str) -> None:
    """Refuse the human style where the expert has no human strategies (gate draws its gate already)."""
    if style == "human" and task == "gate":
        raise ValueError("--style human is for lift, can and square; gate's expert already draws its gate per episode")


@dataclass(frozen=True, kw_only=True)
class CollectConfig:
    """Scripted demonstrations into a robomimic-layout HDF5 file."""

    task: str
    """task to demonstrate (a d3p_sim task: lift, can, square, ...)"""
    out: Path
    """HDF5 file to write (replaced atomically); its stats go beside it (.stats.json)"""
    num_demos: int = 100
    """successful episodes to keep"""
    workers: int = 2
    """parallel environment processes"""
    action_noise: float = 0.1
    """std of the Gaussian noise on executed actions (the recorded action is the clean one)"""
    jitter: float = 0.01
    """per-episode waypoint jitter scale, in metres"""
    fault_rate: float = 0.0
    """share of episodes with one executed gripper fault the expert recovers from (Square only)"""
    turn_fault_rate: float = 0.0
    """share of episodes whose first wrist turn goes, executed only, toward the other grasp (Square only)"""
    grasp_yaw: GraspYaw = "home"
    """Square: of the two grasps, the one nearer the wrist's home yaw or its current yaw"""
    style: DemoStyle = "scripted"
    """"human": each episode draws a strategy the observation does not reveal (Lift: which faces to
    grasp across, Can: one of two carrying arcs, Square: which of the two grasps and which peg
    orientation) and teleoperation variety (speed, pauses, a delayed gripper close)"""
    idle: HumanIdle = "recorded"
    """style human: its pauses and late closes in the labels ("recorded") or in execution only ("executed")"""
    seed: int = 0
    """seed of the first episode; episode i uses seed + i"""
    post_success_steps: int = 20
    """steps recorded after the first success (holding, releasing)"""
    command: Command = field(default_factory=list)

    def __post_init__(self) -> None:
        check_task(self.task)
        if self.num_demos < 1 or self.workers < 1 or self.post_success_steps < 0:
            raise ValueError("num_demos and workers must be >= 1 and post_success_steps >= 0")
        check_style(self.task, self.style)


@dataclass(frozen=True, kw_only=True)
class CheckExpertConfig:
    """Success rate of the scripted expert over N seeded episodes."""

    task: str
    """task to run"""
    episodes: int = 50
    """episodes, seeds seed .. seed + episodes - 1"""
    workers: int = 2
    """parallel environment processes"""
    action_noise: float = 0.0
    """std of the executed-action noise (0: clean)"""
    jitter: float = 0.0
    """waypoint jitter, in metres"""
    grasp_yaw: GraspYaw = "home"
    """Square: of the two grasps, the one nearer the wrist's home yaw or its current yaw"""
    style: DemoStyle = "scripted"
    """"scripted" or "human" (see collect --help)"""
    seed: int = 0
    """seed of the first episode"""
    out: Path | None = None
    """also write the result as JSON here"""
    command: Command = field(default_factory=list)

    def __post_init__(self) -> None:
        check_task(self.task)
        if self.episodes < 1 or self.workers < 1:
            raise ValueError(f"episodes and workers must be >= 1, got {self.episodes} and {self.workers}")
        check_style(self.task, self.style)


@dataclass(frozen=True, kw_only=True)
class AttachAdaptorConfig:
    """Copy a checkpoint and give it a fresh, untrained stride adaptor (for exercising d3p mode)."""

    checkpoint: Path
    """source checkpoint directory (its adaptor, if any, is replaced)"""
    out: Path
    """directory of the new checkpoint"""
    init_stride: float = 1.5
    """initial mean stride; 1.5 keeps all 10 levels (NFE 10, the paper's c = 10)"""
    seed: int = 0
    """seed of the adaptor's initial weights"""
    command: Command = field(default_factory=list)


@dataclass(kw_only=True)
class SupervisedConfig:
    """What behaviour cloning and distillation share: the data, AdamW, the EMA, saving."""

    dataset: Path
    """robomimic-layout HDF5 demonstrations"""
    out: Path
    """checkpoint directory (also its resume state and log.csv); rerun with the same --out to resume"""
    iterations: int
    """gradient steps"""
    batch_size: int
    """samples per gradient step"""
    lr: float
    """peak learning rate"""
    lr_min: float = 1e-5
    """final (minimum) learning rate"""
    weight_decay: float = 1e-6
    """AdamW weight decay"""
    ema_decay: float = 0.999
    """decay of the EMA of the weights; the checkpoint ships the EMA copy"""
    checkpoint_every: int
    """iterations between checkpoints"""
    log_every: int
    """iterations between log.csv rows"""
    seed: int = 0
    """random seed"""
    threads: int = 1
    """torch intra-op threads"""
    device: str = "auto"
    """'auto' (CUDA when available), 'cpu' or 'cuda[:N]'"""
    command: Command = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "checkpoint_every", "log_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.lr_min <= self.lr:
            raise ValueError(f"need 0 < lr_min <= lr, got lr {self.lr}, lr_min {self.lr_min}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")


@dataclass(kw_only=True)
class BCConfig(SupervisedConfig):
    """Behaviour cloning of the base diffusion policy (resumable)."""

    task: str
    """task the dataset is for"""
    iterations: int = 60_000
    """gradient steps"""
    batch_size: int = 256
    """samples per gradient step"""
    lr: float = 3e-4
    """peak learning rate, cosine-decayed to lr_min"""
    ema_start: int = 1_000
    """iteration at which the EMA starts tracking"""
    hidden_dim: int = 512
    """width of the residual MLP"""
    num_blocks: int = 1
    """residual blocks of two layers (1, as DPPO)"""
    canonical_quats: bool = True
    """one sign per quaternion observation (see Normalizer); --no-canonical-quats keeps the simulator's"""
    checkpoint_every: int = 5_000
    """iterations between checkpoints"""
    log_every: int = 200
    """iterations between log.csv rows"""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_task(self.task)
        if self.ema_start < 0 or self.hidden_dim < 1 or self.num_blocks < 1:
            raise ValueError("ema_start must be >= 0, hidden_dim and num_blocks >= 1")


@dataclass(kw_only=True)
class DistillConfig(SupervisedConfig):
    """Consistency-policy distillation of a diffusion policy (the CP baseline; resumable).

    Trains a student that jumps between noise levels in one evaluation (DSM + CTM under the
    pseudo-Huber distance), starting from the teacher's weights; sample it with --sampler cp:K.
    Defaults are the paper's table but for the length (the paper: 1500 epochs)."""

    teacher: Path
    """the diffusion policy to distil (the paper: the DPPO-fine-tuned one)"""
    iterations: int = 3_000
    """gradient steps"""
    batch_size: int = 512
    """samples per gradient step"""
    lr: float = 1e-4
    """peak learning rate of each cosine cycle"""
    warmup: int = 100
    """iterations of linear warm-up at the start of each cycle"""
    cycle: int = 0
    """iterations per cosine cycle; 0 = one cycle over the whole run"""
    w_dsm: float = 1.0
    """weight of the DSM loss"""
    w_ctm: float = 1.0
    """weight of the CTM loss"""
    huber_c: float = 0.0
    """pseudo-Huber constant; 0 = 0.00054 * sqrt(chunk size)"""
    checkpoint_every: int = 500
    """iterations between checkpoints"""
    log_every: int = 50
    """iterations between log.csv rows"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.warmup < 0 or self.cycle < 0 or self.huber_c < 0:
            raise ValueError("warmup, cycle and huber_c must be >= 0")


@dataclass(kw_only=True)
class EvalConfig:
    """Roll a checkpoint out in parallel environments, each sampler on the same seeded episodes."""

    checkpoint: Path
    """checkpoint directory"""
    out: Path | None = None
    """results directory (None: <checkpoint>/eval); rerun with the same --out to resume"""
    samplers: Annotated[list[str], tyro.conf.arg(name="sampler"), tyro.conf.UseAppendAction] = field(default_factory=list)
    """'fixed:K' (K in 1..10), 'd3p' (a checkpoint with an adaptor), 'cp:K' (a consistency student) or
    'falcon:EPS'; repeat for several (none given: fixed:10)"""
    episodes: int = 50
    """episodes per sampler"""
    workers: int = 2
    """parallel environment processes"""
    seed: int = EVAL_SEED_BASE
    """seed of the first episode"""
    horizon: int | None = None
    """episode length (None: the task's horizon)"""
    device: str = "cpu"
    """device of the policy in each worker"""
    episodes_from: Path | None = None
    """an earlier evaluation of the same checkpoint and horizon: its episodes of these samplers and seeds are copied in, not run again (an episode is a function of its seed)"""
    command: Command = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.samplers:
            self.samplers = ["fixed:10"]
        if self.episodes < 1 or self.workers < 1:
            raise ValueError(f"episodes and workers must be >= 1, got {self.episodes} and {self.workers}")

    @property
    def results(self) -> Path:
        """Where the episodes and the summary go."""
        return self.out if self.out is not None else self.checkpoint / "eval"


@dataclass(kw_only=True)
class CriticalityConfig:
    """The paper's empirical study: perturbed-return Monte Carlo, a return predictor, and D3P's NFE beside it.

    Runs the expert with one Gaussian-perturbed action per episode, fits D_phi(o, a) to the
    return after the perturbation, and (with --d3p) plots D_phi and the D3P policy's NFE along the
    same episodes. Rerun to resume."""

    expert: Path
    """the expert policy (a diffusion policy with > 90% success)"""
    out: Path
    """results directory (episodes.jsonl, predictor, summary.json, figure)"""
    d3p: Path | None = None
    """a D3P checkpoint of the same task: plot its NFE beside D_phi"""
    episodes: int = 1000
    """L: Monte-Carlo episodes, one perturbed action each"""
    sampler: str = "fixed:10"
    """the expert's sampler"""
    noise_std: float = 0.1
    """v: std of the action perturbation (the paper's 0.1)"""
    gamma: float = 0.99
    """discount of the perturbed return (the paper's 0.99)"""
    workers: int = 2
    """parallel environment processes"""
    seed: int = CRITICALITY_SEED_BASE
    """seed of the first episode"""
    hidden: int = 256
    """width of the return predictor"""
    epochs: int = 300
    """epochs of the predictor's fit"""
    batch_size: int = 256
    """minibatch of the predictor's fit"""
    lr: float = 3e-4
    """learning rate of the predictor's fit"""
    weight_decay: float = 1e-4
    """weight decay of the predictor's fit"""
    trace_seeds: list[int] = field(default_factory=lambda: [EVAL_SEED_BASE + i for i in range(6)])
    """the evaluation episodes the figure follows"""
    horizon: int | None = None
    """episode length (None: the task's)"""
    paired: bool = False
    """also run every seed without its perturbation (twice the episodes): the summary then gives the return and success each slip cost"""
    episodes_from: Path | None = None
    """read the Monte-Carlo episodes from this earlier study of the same expert and settings instead of running them (to study another D3P policy on them)"""
    command: Command = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.episodes_from is not None and Path(self.episodes_from).resolve() == Path(self.out).resolve():
            raise ValueError("episodes_from must be another study's folder than out")
        if self.episodes < 10 or self.workers < 1 or self.epochs < 1:
            raise ValueError("episodes must be >= 10, workers and epochs >= 1")
        if not (self.noise_std > 0 and 0 < self.gamma <= 1):
            raise ValueError(f"noise_std must be > 0 and gamma in (0, 1], got {self.noise_std}, {self.gamma}")


@dataclass(frozen=True, kw_only=True)
class TraceConfig:
    """One episode: the NFE of every chunk with the task phase marked (JSON + PNG)."""

    checkpoint: Path
    """checkpoint directory"""
    out: Path
    """directory for trace.json and nfe_along_episode.png"""
    sampler: str = "d3p"
    """'d3p' or 'fixed:K'"""
    seed: int = EVAL_SEED_BASE
    """episode seed (the first evaluation episode by default)"""
    horizon: int | None = None
    """episode length (None: the task's)"""
    command: Command = field(default_factory=list)


@dataclass(kw_only=True)
class RLCommand:
    """DPPO fine-tuning and D3P joint training from a BC checkpoint (resumable).

    Runs the paper's three stages (mode d3p) or fixed-step DPPO (mode dppo) with the task's
    preset: every RLConfig field is a flag, its default the preset's. Rerunning the same command
    after an interruption continues from the last checkpoint."""

    checkpoint: Path
    """the base policy (a BC checkpoint)"""
    out: Path
    """checkpoint directory to write (and resume from)"""
    env_backend: Literal["processes", "ray"] | None = None
    """where the environment workers run: processes on this machine (the default), or Ray actors
    (a local Ray unless --ray-address)"""
    ray_address: str | None = None
    """a running Ray cluster (ray start --head) for the environment workers; implies --env-backend ray"""
    config: RLConfig
    command: Command = field(default_factory=list)

    def backend(self) -> Literal["processes", "ray"]:
        if self.env_backend == "processes" and self.ray_address:
            raise ValueError("--ray-address needs --env-backend ray (or leave --env-backend out)")
        return self.env_backend or ("ray" if self.ray_address else "processes")
