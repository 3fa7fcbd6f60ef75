"""``gate``: a controlled task where the denoising steps an action needs are known in advance.

A point mass moves in the square [-1, 1]² toward a goal band on the right (x ≥ ``GOAL_X``). A
wall at x = 0 stands in the way, with a gate at y = +``GATE_Y`` and another at y = −``GATE_Y``.
Touching the wall outside a gate is a crash: the mass stops there for the rest of the episode.

The demonstrations (``d3p_training.experts.GateExpert``) drive straight right to the decision
line x = ``DECIDE_X``. There they turn toward one of the two gates, chosen at random for each
episode, steer for a point in front of it, and drive through it to the goal. The observation is
the position and the last step's velocity.

Where the steps matter, measured (``scripts/probes/gate_signal.py`` on the BC policy of
``checkpoints/gate-bc``, 400 held-out episodes from seed 400000; the design was settled on seeds
from 100000): a one-step sample costs success in two places, ``CRITICAL``. One is the "turn",
from the decision line to the wall, where the action must steer for a gate that depends on the
state. The other is the "start", the first chunk, asked for at rest, where a one-step sample
zig-zags. It is harmless elsewhere, where the mass drives straight. One step everywhere succeeds
in 53% of episodes. Two steps at the start and in the turn and one elsewhere (NFE 1.31) succeed
in 92%, more than two steps everywhere (86.5%) or ten (81%). The reverse, two steps except at the
start and in the turn, gives 46.5%. So an adaptor that allocates spends its steps there.

Deterministic given the episode seed: the start height is drawn from it, and nothing else is
random. Pure numpy, microseconds a step. The reward is 1 on every step in the goal band, and
episodes run to the horizon, as for the robosuite tasks.
"""

from __future__ import annotations

from typing import Any

import numpy as np

SPEED = 0.05  # distance per step at full action
WALL_X = 0.0
WALL_HALF = 0.04  # the wall's half-thickness
GATE_Y = 0.6  # the gates' centres, ± this
GATE_HALF = 0.12  # the gates' half-width
GOAL_X = 0.8
START_X = -0.8
START_Y = 0.3  # start heights are drawn from U(-START_Y, START_Y)
DECIDE_X = -0.4  # where the demonstrations turn toward their gate


def in_gate(y: float) -> bool:
    return abs(abs(y) - GATE_Y) <= GATE_HALF


def free(pos: np.ndarray) -> bool:
    """Whether the mass may stand at ``pos``: anywhere but inside the wall outside the gates."""
    return not (abs(pos[0] - WALL_X) <= WALL_HALF and not in_gate(pos[1]))


PHASES = ("start", "approach", "turn", "exit", "goal")
# The phases where a one-step sample costs success, measured by ``scripts/probes/gate_signal.py``
# (see the module docstring): an adaptor that allocates spends its steps here.
CRITICAL = ("start", "turn")


def phase(obs: np.ndarray) -> str:
    """Where the mass is, from a flat observation (x, y, vx, vy): "start" (at rest on the start
    line: the episode's first chunk), "approach" (before the decision line), "turn" (from the
    decision line to the wall: steering for a gate), "exit" (through the wall) or "goal" (in the
    goal band)."""
    x = float(obs[0])
    if x <= START_X + 1e-6 and not np.any(obs[2:4]):
        return "start"
    if x >= GOAL_X:
        return "goal"
    if x > WALL_X + WALL_HALF:
        return "exit"
    return "turn" if x >= DECIDE_X else "approach"


class GateEnv:
    """The ``gate`` task behind the interface of ``d3p_sim.TaskEnv``."""

    def __init__(self, spec: Any, seed: int | None = None):
        self.spec = spec
        self.t = 0
        self.pos = np.array([START_X, 0.0])
        self.vel = np.zeros(2)
        self.crashed = False

    def reset(self, seed: int | None = None) -> np.ndarray:
        rng = np.random.default_rng(seed)
        self.pos = np.array([START_X, rng.uniform(-START_Y, START_Y)])
        self.vel = np.zeros(2)
        self.crashed = False
        self.t = 0
        return self.flat()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        a = np.clip(np.asarray(action, dtype=np.float64)[:2], -1.0, 1.0)
        new = np.clip(self.pos + SPEED * a, -1.0, 1.0)
        if self.crashed or not free(new):
            self.crashed = True
            new = self.pos
        self.vel = (new - self.pos) / SPEED
        self.pos = new
        self.t += 1
        success = bool(self.pos[0] >= GOAL_X)
        return self.flat(), float(success), success

    def flat(self) -> np.ndarray:
        return np.concatenate([self.pos, self.vel]).astype(np.float32)

    def observation(self) -> dict[str, np.ndarray]:
        flat = self.flat()
        return {"agent_pos": flat[:2], "agent_vel": flat[2:]}

    def sim_state(self) -> np.ndarray:
        return np.array([self.t, *self.pos, *self.vel, float(self.crashed)])

    def obs_shapes(self) -> dict[str, list[int]]:
        return {"agent_pos": [2], "agent_vel": [2]}

    def env_args(self) -> dict[str, Any]:
        return {
            "env_name": self.spec.env_name,
            "type": 0,  # not a robomimic environment
            "env_kwargs": {"speed": SPEED, "gate_y": GATE_Y, "gate_half": GATE_HALF, "goal_x": GOAL_X, "horizon": self.spec.horizon},
        }

    def close(self) -> None:
        pass
