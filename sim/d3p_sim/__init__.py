"""One environment factory for the robosuite tasks D3P is trained, evaluated and served on.

Training (``d3p_training``) and a simulated robot driven through the server (``d3p-client[sim]``)
both use it, so they run the very same environment. It needs robosuite and mujoco, not torch.

Every task runs a Panda arm under robosuite 1.5's default OSC_POSE delta controller at 20 Hz with a
sparse reward: 1 on every step the task is in its success state, 0 otherwise. Episodes always run
to the horizon (``ignore_done``), so the return counts the steps spent in success, as in the paper.
Observations are flattened in robomimic's low-dim order (object state, eef pos, eef quat, gripper).
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# robomimic's observation keys; "object" is robosuite's "object-state".
OBS_KEYS: tuple[str, ...] = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
_ROBOSUITE_KEY = {"object": "object-state"}


@dataclass(frozen=True)
class TaskSpec:
    """Static facts about one task."""

    name: str  # the project's name for it (CLI, checkpoints, server)
    env_name: str  # robosuite's environment class
    horizon: int  # episode length in env steps
    obs_dim: int  # flattened low-dim observation size
    action_dim: int
    horizon_steps: int  # Tp, the action chunk length
    act_steps: int  # Ta, the rows of a chunk that are executed
    quat_slices: tuple[tuple[int, int], ...] = ()  # quaternions in the flat observation (x, y, z, w)
    obs_keys: tuple[str, ...] = OBS_KEYS  # the observation's keys, in the flat order


TASKS: dict[str, TaskSpec] = {
    # Lift's object state: cube pos, cube quat, gripper-to-cube pos. Can's and Square's: object-to-eef
    # pos, object-to-eef quat, object pos, object quat. Then eef pos, eef quat, gripper (robomimic order).
    "lift": TaskSpec("lift", "Lift", 300, 19, 7, 4, 4, quat_slices=((3, 7), (13, 17))),
    "can": TaskSpec("can", "PickPlaceCan", 300, 23, 7, 4, 4, quat_slices=((3, 7), (10, 14), (17, 21))),
    "square": TaskSpec("square", "NutAssemblySquare", 400, 23, 7, 4, 4, quat_slices=((3, 7), (10, 14), (17, 21))),
    # The controlled task (gate.py): a point mass, a wall with two gates; position and velocity observed.
    "gate": TaskSpec("gate", "PointGate", 80, 4, 2, 4, 4, obs_keys=("agent_pos", "agent_vel")),
}


def get_task(name: str) -> TaskSpec:
    """Look a task up by name, with an error that lists the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None


def _quiet_robosuite() -> Any:
    """Import robosuite without its import-time warnings (private macros, optional models)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        logging.disable(logging.WARNING)
        try:
            import robosuite
        finally:
            logging.disable(logging.NOTSET)
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    for name in list(logging.root.manager.loggerDict):
        if name.startswith("robosuite"):
            logging.getLogger(name).setLevel(logging.ERROR)
    return robosuite


def observation(obs: dict[str, np.ndarray], keys: tuple[str, ...] = OBS_KEYS) -> dict[str, np.ndarray]:
    """The policy's observation from robosuite's dict: each key as float32 (robomimic's names)."""
    return {k: np.asarray(obs[_ROBOSUITE_KEY.get(k, k)], dtype=np.float32) for k in keys}


def flatten_obs(obs: dict[str, np.ndarray], keys: tuple[str, ...] = OBS_KEYS) -> np.ndarray:
    """Concatenate robosuite's observation dict in robomimic order. Returns (obs_dim,) float32."""
    return np.concatenate([v.ravel() for v in observation(obs, keys).values()])


def make_env(task: str, seed: int | None = None) -> Any:
    """The environment of a task: ``TaskEnv`` for a robosuite task, ``gate.GateEnv`` for the
    controlled task. Both have ``spec``, ``t``, ``reset(seed)``, ``step(action)``,
    ``observation()``, ``sim_state()``, ``obs_shapes()``, ``env_args()`` and ``close()``."""
    spec = get_task(task)
    if spec.env_name == "PointGate":
        from .gate import GateEnv

        return GateEnv(spec, seed)
    return TaskEnv(task, seed)


class TaskEnv:
    """A robosuite task with a flat observation, a sparse reward and per-episode seeding.

    ``reset(seed)`` makes the initial object placement a function of the seed, so two policies can
    be evaluated on the same initial states. ``seed`` here fixes what robosuite draws once when it
    builds the model (Lift's cube size): 0 unless given, so every process builds the same scene
    and an episode's seed alone decides it, whichever worker runs it.
    """

    def __init__(self, task: str, seed: int | None = None):
        self.spec = get_task(task)
        suite = _quiet_robosuite()
        self.raw = suite.make(
            self.spec.env_name,
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=False,
            control_freq=20,
            horizon=self.spec.horizon,
            ignore_done=True,
            hard_reset=False,
            seed=0 if seed is None else seed,
        )
        self.t = 0
        self._obs: dict[str, np.ndarray] = {}

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; returns the flat observation (obs_dim,)."""
        if seed is not None:
            # The placement samplers hold a reference to env.rng: reseed it in place.
            self.raw.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self._obs = self.raw.reset()
        self.t = 0
        return flatten_obs(self._obs)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Apply one action (action_dim,) in [-1, 1]. Returns (obs, reward, success)."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._obs, _, _, _ = self.raw.step(action)
        self.t += 1
        success = bool(self.raw._check_success())
        return flatten_obs(self._obs), float(success), success

    @property
    def obs_dict(self) -> dict[str, np.ndarray]:
        """The last raw observation dict (robosuite keys)."""
        return self._obs

    def observation(self) -> dict[str, np.ndarray]:
        """The last observation by the policy's keys (robomimic's names), float32."""
        return observation(self._obs, self.spec.obs_keys)

    def sim_state(self) -> np.ndarray:
        """The simulator's flat state (what robomimic stores as ``states``)."""
        return np.asarray(self.raw.sim.get_state().flatten())

    def obs_shapes(self) -> dict[str, list[int]]:
        """Shapes of the observation keys, in order, as stored in checkpoints and datasets."""
        return {k: list(v.shape) for k, v in self.observation().items()}

    def env_args(self) -> dict[str, Any]:
        """robomimic-style ``env_args`` describing how to rebuild this environment."""
        return {
            "env_name": self.spec.env_name,
            "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
            "env_kwargs": {
                "robots": ["Panda"],
                "controller": "BASIC/OSC_POSE (robosuite 1.5 default)",
                "control_freq": 20,
                "reward_shaping": False,
                "horizon": self.spec.horizon,
                "use_object_obs": True,
                "use_camera_obs": False,
            },
        }

    def close(self) -> None:
        self.raw.close()


# --- one episode ----------------------------------------------------------------------------------
@dataclass
class Chunk:
    """What a policy answers for one observation: the rows to execute, and what they cost."""

    actions: np.ndarray  # (n, action_dim): the chunk's first Ta rows
    nfe: int = 0
    levels: list[int] = field(default_factory=list)


@dataclass
class Episode:
    seed: int | None
    steps: int
    total_return: float
    first_success_step: int | None
    chunks: list[dict[str, Any]]  # per chunk: t (its first env step), nfe, levels, and what on_chunk added
    rewards: list[float] = field(default_factory=list)  # per env step

    @property
    def success(self) -> bool:
        return self.first_success_step is not None


def run_episode(
    env: TaskEnv,
    act: Callable[[np.ndarray], Chunk],
    seed: int | None = None,
    horizon: int | None = None,
    on_chunk: Callable[[int, np.ndarray, bool], dict[str, Any]] | None = None,
    on_action: Callable[[int, np.ndarray, np.ndarray, bool], np.ndarray] | None = None,
) -> Episode:
    """One episode to the horizon: ask ``act`` for a chunk on the current flat observation, execute
    its rows, repeat. ``act`` is any policy, in-process or behind the server. ``on_chunk(t, obs,
    solved_so_far)`` runs before each chunk is asked for, and what it returns is kept in that
    chunk's record (the NFE trace labels task phases with it). ``on_action(t, obs, action,
    solved_so_far)`` runs before each env step and returns the action to execute (the criticality
    study perturbs one)."""
    horizon = horizon or env.spec.horizon
    obs = env.reset(seed=seed)
    t, first = 0, None
    chunks: list[dict[str, Any]] = []
    rewards: list[float] = []
    while t < horizon:
        record: dict[str, Any] = {"t": t, **(on_chunk(t, obs, first is not None) if on_chunk else {})}
        chunk = act(obs)
        record.update(nfe=chunk.nfe, levels=chunk.levels)
        chunks.append(record)
        for a in chunk.actions:
            if on_action is not None:
                a = on_action(t, obs, a, first is not None)
            obs, reward, success = env.step(a)
            rewards.append(reward)
            if success and first is None:
                first = t
            t += 1
            if t >= horizon:
                break
    return Episode(seed, t, float(sum(rewards)), first, chunks, rewards)
