"""Scripted experts that read the privileged object pose and drive the Panda through the task.

Each expert is a small state machine over waypoints (approach, descend, grasp, lift, move,
place/insert, release). Diversity for behaviour cloning comes from two sources: waypoint jitter
(drawn once per episode) and per-step Gaussian action noise. The *executed* action carries the
noise; the *recorded* action is the expert's clean command for the state it is in, so the dataset
teaches how to recover from perturbed states (DART-style data collection).

The Square expert also notices its own failures (a grasp that missed, a nut that slipped out, an
insertion that jammed on the peg) and starts that part again. So that such recoveries appear in the
data, ``fault_rate`` makes a share of episodes suffer one fault in *execution only*: the gripper
opens for a few steps while the nut is carried. ``turn_fault_rate`` does the same for the first
turn of the wrist: it turns toward the other of the two grasps pi apart for a few steps, as a
policy does near the nut yaws where the expert's choice between them jumps (style "human": either
way round, into the wider range its wrist turns in). The recorded labels
stay the expert's clean commands, so the dataset shows the state after a fault and the way back,
never the fault itself.

``style="human"`` makes the data look like teleoperation rather than a script (see ``Human``): each
episode draws a strategy the observation does not reveal and whose average fails (Lift: which pair
of faces to grasp across; Can: one of two carrying routes; Square: which of the two grasps pi apart
and which of the peg's square orientations), a speed, pauses at phase changes and a delay before
the gripper closes. The labels record what the person did, pauses and delays included.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass

import numpy as np

from d3p_sim import TaskEnv

from .configs import DemoStyle, GraspYaw, HumanIdle

# Panda under OSC_POSE: an action of 1 asks for a 5 cm / 0.5 rad offset of the goal.
_POS_GAIN = 12.0  # action per metre of position error
_ROT_GAIN = 1.5  # action per radian of orientation error
_OPEN, _CLOSE = -1.0, 1.0
# The eef frame of the Panda at its home pose: x forward, y left-negated, z pointing down.
_DOWN = np.diag([1.0, -1.0, -1.0])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if math.sin(angle) < 1e-4:  # angle close to pi: take the axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        axis[1] = math.copysign(axis[1], r[0, 1] if axis[0] > 0 else r[1, 2])
        axis[2] = math.copysign(axis[2], r[0, 2] if axis[0] > 0 else r[1, 2])
        return axis * angle
    return w / (2.0 * math.sin(angle)) * angle


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _yaw_of(mat: np.ndarray) -> float:
    """Yaw of a body's x axis projected on the table."""
    return math.atan2(mat[1, 0], mat[0, 0])


GRASP_YAW_CHOICES: tuple[str, ...] = typing.get_args(GraspYaw)
STYLES: tuple[str, ...] = typing.get_args(DemoStyle)
IDLE_CHOICES: tuple[str, ...] = typing.get_args(HumanIdle)


@dataclass(frozen=True)
class Human:
    """The teleoperation variety of ``style="human"``, drawn once per episode."""

    speed: tuple[float, float] = (0.5, 1.0)  # scale of the translation speed limit
    pause_rate: float = 0.3  # chance of a pause at each phase change
    pause_steps: tuple[int, int] = (3, 12)  # its length, steps (inclusive)
    close_delay: tuple[int, int] = (0, 8)  # steps the gripper stays open at the grasp pose (inclusive)


@dataclass
class ExpertConfig:
    """Diversity settings for scripted demonstrations."""

    action_noise: float = 0.0  # std of Gaussian noise added to executed position/rotation actions
    jitter: float = 0.0  # scale (metres) of per-episode waypoint jitter
    fault_rate: float = 0.0  # share of episodes with one executed (never recorded) fault, where the expert has them
    # Square: of the two grasps pi apart, take the one nearer the wrist's home yaw ("home"), or the one
    # nearer the wrist's yaw now ("current"), so a wrist already turning one way keeps going.
    grasp_yaw: str = "home"
    # Square: share of episodes whose first wrist turn goes, in execution only, toward the other grasp.
    turn_fault_rate: float = 0.0
    # "scripted": the expert as written; "human": per-episode strategies and teleoperation variety.
    style: str = "scripted"
    # Style "human": whether its pauses and late closes are in the labels ("recorded", as a
    # teleoperation log has them) or in execution only ("executed": the labels keep commanding what
    # the expert would, as for the noise, so no label says "wait").
    idle: str = "recorded"

    def __post_init__(self) -> None:
        for name in ("action_noise", "jitter"):
            if getattr(self, name) < 0:
                raise ValueError(f"ExpertConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("fault_rate", "turn_fault_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ExpertConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.grasp_yaw not in GRASP_YAW_CHOICES:
            raise ValueError(f"ExpertConfig.grasp_yaw must be one of {', '.join(GRASP_YAW_CHOICES)}, got {self.grasp_yaw!r}")
        if self.style not in STYLES:
            raise ValueError(f"ExpertConfig.style must be one of {', '.join(STYLES)}, got {self.style!r}")
        if self.idle not in IDLE_CHOICES:
            raise ValueError(f"ExpertConfig.idle must be one of {', '.join(IDLE_CHOICES)}, got {self.idle!r}")


class Expert:
    """Base class: a waypoint follower with a phase machine implemented by subclasses."""

    phases: tuple[str, ...] = ()
    human = Human()

    def __init__(self, config: ExpertConfig | None = None, rng: np.random.Generator | None = None):
        self.config = config or ExpertConfig()
        self.rng = rng or np.random.default_rng()
        self.phase = ""
        self.fault_steps = 0  # while > 0, the executed gripper command is "open" (see SquareExpert)
        self.executed: np.ndarray | None = None  # set by command(): execute this instead of the label
        self.recoveries: list[str] = []  # what the expert started again, in order
        self.strategy: dict[str, str] = {}  # the per-episode choices of style "human", by name
        self.speed_scale = 1.0
        self.close_delay = 0
        self.pause_left = 0
        self._grip = _OPEN  # the last gripper command, held through a pause
        self._last_clean = np.zeros(7)  # the last command, the label of an executed-only pause

    @property
    def is_human(self) -> bool:
        return self.config.style == "human"

    def begin_episode(self) -> None:
        """Draws the teleoperation variety of style "human" (none otherwise, so scripted datasets
        keep their random streams). Subclasses call it first in ``reset`` and then draw their
        strategies."""
        self.phase, self.strategy, self.pause_left, self._grip = "", {}, 0, _OPEN
        self.speed_scale, self.close_delay = 1.0, 0
        if self.is_human:
            self.speed_scale = float(self.rng.uniform(*self.human.speed))
            self.close_delay = int(self.rng.integers(*self.human.close_delay, endpoint=True))

    def choose(self, name: str, options: tuple[str, ...]) -> str:
        """One of ``options`` at random (style "human"), or the first; recorded in ``strategy``."""
        pick = options[int(self.rng.integers(len(options)))] if self.is_human else options[0]
        self.strategy[name] = pick
        return pick

    # --- to implement -----------------------------------------------------------------------------
    def reset(self, env: TaskEnv) -> None:
        raise NotImplementedError

    def command(self, env: TaskEnv) -> np.ndarray:
        """The clean action (7,) for the current state; advances the phase machine."""
        raise NotImplementedError

    # --- shared -----------------------------------------------------------------------------------
    def act(self, env: TaskEnv) -> tuple[np.ndarray, np.ndarray]:
        """Returns (clean action to record, noisy action to execute)."""
        if self.pause_left > 0:  # a person resting on the controls: hold still, keep the grip
            self.pause_left -= 1
            still = np.zeros(7)
            still[6] = self._grip
            if self.config.idle == "recorded":
                clean = still
            else:  # executed only: the label stays the command from before the pause (the robot has
                # not moved since, and the phase machine must not run on while it stands still)
                clean = self._last_clean.copy()
                self.executed = still
        else:
            clean = self.command(env)
            self._grip = float(clean[6])
            self._last_clean = clean
        noisy = (clean if self.executed is None else self.executed).copy()
        self.executed = None
        if self.config.action_noise > 0:
            noisy[:6] += self.rng.normal(0.0, self.config.action_noise, size=6)
        if self.fault_steps > 0:
            self.fault_steps -= 1
            noisy[6] = _OPEN
        return clean, np.clip(noisy, -1.0, 1.0)

    def _jitter(self, n: int = 3) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=n) * self.config.jitter

    @staticmethod
    def eef(env: TaskEnv) -> tuple[np.ndarray, np.ndarray]:
        """Grip-site position (3,) and rotation matrix (3, 3) of the end effector."""
        sim, robot = env.raw.sim, env.raw.robots[0]
        site = robot.eef_site_id["right"]
        return np.array(sim.data.site_xpos[site]), np.array(sim.data.site_xmat[site]).reshape(3, 3)

    def move(self, env: TaskEnv, target: np.ndarray, yaw: float, grip: float, speed: float = 1.0) -> np.ndarray:
        """Action toward a grip-site position and a downward gripper turned by ``yaw``."""
        pos, rot = self.eef(env)
        speed *= self.speed_scale
        dpos = np.clip(_POS_GAIN * (target - pos), -speed, speed)
        drot = np.clip(_ROT_GAIN * _rotvec(_rot_z(yaw) @ _DOWN @ rot.T), -1.0, 1.0)
        return np.concatenate([dpos, drot, [grip]])

    @staticmethod
    def reached(env: TaskEnv, target: np.ndarray, tol: float) -> bool:
        return bool(np.linalg.norm(Expert.eef(env)[0] - target) < tol)

    def _advance(self, nxt: str) -> None:
        if self.is_human and self.phase and self.rng.random() < self.human.pause_rate:
            self.pause_left = int(self.rng.integers(*self.human.pause_steps, endpoint=True))
        self.phase = nxt
        self._phase_steps = 0

    def _pick(
        self,
        env: TaskEnv,
        grasp: np.ndarray,
        yaw: float,
        hover: float,
        approach_tol: float,
        descend_tol: float,
        descend_speed: float = 0.5,
        approach_timeout: int | None = None,
    ) -> np.ndarray | None:
        """The shared approach → descend → grasp phases; None once the object is grasped."""
        if self.phase == "approach":
            target = grasp + np.array([0.0, 0.0, hover])
            timed_out = approach_timeout is not None and self._phase_steps > approach_timeout
            if self.reached(env, target, approach_tol) or timed_out:
                self._advance("descend")
            return self.move(env, target, yaw, _OPEN)
        if self.phase == "descend":
            if self.reached(env, grasp, descend_tol) or self._phase_steps > 40:
                self._advance("grasp")
            return self.move(env, grasp, yaw, _OPEN, speed=descend_speed)
        if self.phase == "grasp":
            late = self._phase_steps <= self.close_delay  # a person may close late
            if self._phase_steps > 10 + self.close_delay:
                self._advance("lift")
            if late and self.config.idle == "executed":
                self.executed = self.move(env, grasp, yaw, _OPEN)
                return self.move(env, grasp, yaw, _CLOSE)
            return self.move(env, grasp, yaw, _OPEN if late else _CLOSE)
        return None


def _nearest_grasp_yaw(object_yaw: float, symmetry: float, current: float = 0.0) -> float:
    """Gripper yaw closest to ``current`` among object_yaw + n * symmetry."""
    n = round((current - object_yaw) / symmetry)
    return object_yaw + n * symmetry


class LiftExpert(Expert):
    """Grasp the cube across two faces and lift it 15 cm. Of the two pairs of faces, the scripted
    expert grasps across the one that needs the smaller wrist turn from home; a "human" one draws
    the pair per episode (the other is a quarter turn further; between them the fingers would
    meet the cube's edges)."""

    phases = ("approach", "descend", "grasp", "lift")

    def reset(self, env: TaskEnv) -> None:
        self.begin_episode()
        self._advance("approach")
        self.offset = self._jitter() * np.array([1.0, 1.0, 0.3])
        self.lift_height = 0.15 + abs(self._jitter(1)[0])
        self.face_turn = math.pi / 2 if self.choose("faces", ("nearer", "quarter turn")) == "quarter turn" else 0.0

    def command(self, env: TaskEnv) -> np.ndarray:
        sim = env.raw.sim
        cube = np.array(sim.data.body_xpos[env.raw.cube_body_id])
        yaw = _nearest_grasp_yaw(_yaw_of(sim.data.body_xmat[env.raw.cube_body_id].reshape(3, 3)), math.pi / 2) + self.face_turn
        self._phase_steps += 1
        grasp = cube + self.offset + np.array([0.0, 0.0, -0.005])
        picking = self._pick(env, grasp, yaw, hover=0.08, approach_tol=0.012, descend_tol=0.008)
        if picking is not None:
            return picking
        target = grasp.copy()
        target[2] = env.raw.model.mujoco_arena.table_offset[2] + self.lift_height
        return self.move(env, target, yaw, _CLOSE, speed=0.6)


class CanExpert(Expert):
    """Pick the can from the left bin and drop it in its quadrant of the right bin. The scripted
    expert carries it straight across; a "human" one draws per episode whether to carry it along
    an arc bowed toward the robot or one bowed upward (``arc`` metres at the middle of the way; the
    place lies at the edge of the arm's reach, so an arc away from the robot would not fit)."""

    phases = ("approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat")
    arc = 0.12
    _ROUTES = {"straight": np.zeros(3), "near arc": np.array([-1.0, 0.0, 0.0]), "high arc": np.array([0.0, 0.0, 1.0])}

    def reset(self, env: TaskEnv) -> None:
        self.begin_episode()
        self._advance("approach")
        self.route = self.arc * self._ROUTES[self.choose("route", ("near arc", "high arc") if self.is_human else ("straight",))]
        self.carry_start: np.ndarray | None = None
        raw = env.raw
        self.offset = self._jitter() * np.array([0.5, 0.5, 0.3])
        place = np.array(raw.target_bin_placements[raw.object_to_id["can"]], dtype=float)
        # The quadrant's centre lies at the edge of the arm's reach: aim a few cm inside it.
        centre = np.array(raw.bin2_pos, dtype=float)
        inward = centre[:2] - place[:2]
        place[:2] += 0.05 * inward / np.linalg.norm(inward) + self._jitter(2)
        self.place = place
        self.carry_height = 1.0 + abs(self._jitter(1)[0])

    def command(self, env: TaskEnv) -> np.ndarray:
        raw = env.raw
        can = np.array(raw.sim.data.body_xpos[raw.obj_body_id["Can"]])
        self._phase_steps += 1
        yaw = 0.0
        grasp = can + self.offset + np.array([0.0, 0.0, 0.01])
        pos, _ = self.eef(env)
        picking = self._pick(env, grasp, yaw, hover=0.10, approach_tol=0.015, descend_tol=0.008)
        if picking is not None:
            return picking
        if self.phase == "lift":
            target = np.array([pos[0], pos[1], self.carry_height])
            if abs(pos[2] - self.carry_height) < 0.02:
                self._advance("carry")
            return self.move(env, target, yaw, _CLOSE)
        if self.phase == "carry":
            target = np.array([self.place[0], self.place[1], self.carry_height])
            if np.linalg.norm(pos[:2] - target[:2]) < 0.02 or self._phase_steps > (80 + 40 * self.route.any()) / self.speed_scale:
                self._advance("lower")
            if self.route.any():
                target = self._along_arc(pos, target)
            return self.move(env, target, yaw, _CLOSE)
        if self.phase == "lower":
            target = np.array([self.place[0], self.place[1], self.place[2] + 0.14])
            if self.reached(env, target, 0.015) or self._phase_steps > 40:
                self._advance("release")
            return self.move(env, target, yaw, _CLOSE, speed=0.6)
        if self.phase == "release":
            target = np.array([self.place[0], self.place[1], self.place[2] + 0.14])
            if self._phase_steps > 8:
                self._advance("retreat")
            return self.move(env, target, yaw, _OPEN)
        target = np.array([self.place[0], self.place[1], self.carry_height])
        return self.move(env, target, yaw, _OPEN, speed=0.5)

    def _along_arc(self, pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """A point 4 cm ahead on the arc from where the carry started to ``goal``, bowed by the
        vector ``route`` at its middle (a half sine), for the gripper at ``pos``."""
        if self.carry_start is None:
            self.carry_start = np.array([pos[0], pos[1], goal[2]])
        start = self.carry_start
        span = goal[1] - start[1]
        if abs(span) < 1e-6:
            return goal
        s = float(np.clip((pos[1] - start[1]) / span, 0.0, 1.0))
        s = min(1.0, s + 0.04 / abs(span))
        return start + s * (goal - start) + self.route * math.sin(math.pi * s)


class SquareExpert(Expert):
    """Grasp the square nut by its handle, turn it square to the peg, and drop it over the peg."""

    phases = ("orient", "approach", "descend", "grasp", "lift", "carry", "insert", "release", "retreat")
    handle_reach = 0.066  # grasp point along the handle, from the nut centre (m)
    # Gripper yaws (rad) that OSC reaches without driving joint 7 or joint 6 into a limit: measured
    # from the home pose, joint 7 sits at about 2.33 - yaw, so below about -0.5 rad it hits its
    # limit (2.9); the top stays under pi so yaw never wraps. Wider than pi: a grasp always fits.
    yaw_range = (-0.35, 2.95)
    # Of two grasps pi apart, the one nearer this yaw: small negative yaws fold the arm when it
    # also reaches out, positive ones only turn joint 7.
    preferred_yaw = 1.5
    held_gap = 0.03  # the grip site this far (m) above the nut means the nut is not in the fingers
    fault_length = 8  # executed steps of an open gripper in a fault
    turn_fault_steps = (6, 20)  # executed steps of a wrist turn toward the other grasp (drawn per episode)
    # Style "human": the wrist may turn past pi (joint 7 reaches about 2.33 - 4.5 = -2.2 rad there),
    # so both grasps pi apart fit for about half of the nut yaws; yaws are then tracked unwrapped.
    human_yaw_top = 4.5
    human_max_turn = 2.6  # the most one command turns toward its target, so OSC never goes the long way

    def reset(self, env: TaskEnv) -> None:
        self.begin_episode()
        self.yaw = _yaw_of(self.eef(env)[1])  # the wrist's yaw, unwrapped from here on (style "human")
        self.start_yaw = self.yaw
        # Which of the two grasps pi apart (where both fit) and which square orientation on the peg.
        self.far_grasp = self.choose("grasp", ("rule", "other")) == "other"
        self.next_place = self.choose("place", ("nearest", "next")) == "next"
        if self.far_grasp:
            rule = self._rule_grasp(self._nut(env)[1], self.start_yaw)
            if self._other_grasp(rule) == rule:
                self.strategy["grasp"] = "other (does not fit: rule)"
        self._advance("orient")
        self.offset = self._jitter() * np.array([0.3, 0.3, 0.0])
        self.carry_height = 1.02 + abs(self._jitter(1)[0])
        self.place_yaw: float | None = None
        self.recoveries = []
        self.fault_steps = 0
        # One fault in a share of episodes: the gripper opens this many steps into the lift.
        self.fault_at = int(self.rng.integers(4, 30)) if self.rng.random() < self.config.fault_rate else None
        # And one wrong-way first turn (no draw at all when off, so other datasets keep their streams).
        self.turn_fault = 0
        if self.config.turn_fault_rate > 0 and self.rng.random() < self.config.turn_fault_rate:
            self.turn_fault = int(self.rng.integers(*self.turn_fault_steps, endpoint=True))
            # Style "human" also draws the turn's direction (the scripted one turns the only way in range).
            self.turn_fault_sign = float(self.rng.choice((-1.0, 1.0))) if self.is_human else 0.0

    def _start_over(self, why: str) -> None:
        """Back to the beginning of the pick: open, turn the wrist to the nut, approach again."""
        self.recoveries.append(why)
        self.place_yaw = None
        self._advance("orient")

    def _nut(self, env: TaskEnv) -> tuple[np.ndarray, float]:
        raw = env.raw
        bid = raw.obj_body_id[raw.nuts[0].name]
        return np.array(raw.sim.data.body_xpos[bid]), _yaw_of(raw.sim.data.body_xmat[bid].reshape(3, 3))

    def _grasp_yaw(self, nut_yaw: float, gripper_yaw: float) -> float:
        """The grasp this episode takes: the rule's (``_rule_grasp``), or for style "human" with the
        other grasp drawn, the one pi away from the rule's choice *at the episode's start* (taken
        from the wrist's yaw now, a "current" rule would flip halfway through the turn)."""
        if not (self.is_human and self.far_grasp):
            return self._rule_grasp(nut_yaw, gripper_yaw)
        return self._other_grasp(self._rule_grasp(nut_yaw, self.start_yaw))

    def _rule_grasp(self, nut_yaw: float, gripper_yaw: float) -> float:
        """Of the two grasps pi apart, the one nearer the home yaw or (``grasp_yaw="current"``) the
        one inside ``yaw_range`` nearer the wrist's yaw now. Near the nut yaws where the two are
        equally far from home, "home" flips between them from one episode to the next; "current"
        keeps the one the wrist has started to turn to, a choice the state itself shows."""
        if self.config.grasp_yaw == "home":
            return _nearest_grasp_yaw(nut_yaw + math.pi / 2, math.pi, self.preferred_yaw)
        first = _nearest_grasp_yaw(nut_yaw + math.pi / 2, math.pi, self.yaw_range[0])
        inside = [g for g in (first - math.pi, first, first + math.pi, first + 2 * math.pi) if self.yaw_range[0] <= g <= self.yaw_range[1]]
        return min(inside, key=lambda g: abs(g - gripper_yaw))

    def _other_grasp(self, rule: float) -> float:
        """The grasp pi away from ``rule`` within the human wrist range, or ``rule`` where it does not fit."""
        for other in (rule + math.pi, rule - math.pi):
            if self.yaw_range[0] <= other <= self.human_yaw_top:
                return other
        return rule

    def _track_yaw(self, rot: np.ndarray) -> float:
        """The wrist's yaw now: wrapped to (-pi, pi] for the scripted expert, unwrapped (continuous
        since the reset) for style "human", whose wrist turns past pi."""
        measured = _yaw_of(rot)
        if not self.is_human:
            return measured
        self.yaw += _wrap(measured - self.yaw)
        return self.yaw

    def move(self, env: TaskEnv, target: np.ndarray, yaw: float, grip: float, speed: float = 1.0) -> np.ndarray:
        if self.is_human:  # never ask OSC for a turn it would take the short way round, past a joint limit
            yaw = self.yaw + float(np.clip(yaw - self.yaw, -self.human_max_turn, self.human_max_turn))
        return super().move(env, target, yaw, grip, speed)

    def command(self, env: TaskEnv) -> np.ndarray:
        raw = env.raw
        nut, nut_yaw = self._nut(env)
        peg = np.array(raw.sim.data.body_xpos[raw.peg1_body_id])
        self._phase_steps += 1
        pos, rot = self.eef(env)
        handle_dir = np.array([math.cos(nut_yaw), math.sin(nut_yaw), 0.0])
        wrist_yaw = self._track_yaw(rot)
        # Fingers close along the eef x axis: put the eef y axis along the handle.
        grasp_yaw = self._grasp_yaw(nut_yaw, wrist_yaw)
        grasp = nut + self.handle_reach * handle_dir + self.offset
        grasp[2] = nut[2] + 0.004
        if self.phase == "orient":
            # Turn the wrist first, high above the table, so the arm does not fold into a joint limit
            # while it also translates.
            if self._phase_steps == 1:
                self.hold = pos.copy()
                self.orient_budget = 40 + 2 * self.turn_fault
            if self.turn_fault > 0:
                # Execute a turn toward the other grasp (the label stays the turn toward this one).
                self.turn_fault -= 1
                if self.is_human:
                    # Either way round (drawn at reset), toward the grasp pi away, up to the wrist's
                    # human range: the wrong turns a policy that learned the grasp draw takes.
                    other = float(np.clip(grasp_yaw + self.turn_fault_sign * math.pi, self.yaw_range[0], self.human_yaw_top))
                else:
                    other = grasp_yaw - math.pi if grasp_yaw - math.pi >= self.yaw_range[0] else grasp_yaw + math.pi
                    other = float(np.clip(other, *self.yaw_range))
                self.executed = self.move(env, self.hold, other, _OPEN)
                if self.turn_fault == 0:
                    self.recoveries.append("wrist turned toward the other grasp")
            elif abs(_wrap(wrist_yaw - grasp_yaw)) < 0.05 or self._phase_steps > self.orient_budget:
                self._advance("approach")
            return self.move(env, self.hold, grasp_yaw, _OPEN)
        picking = self._pick(
            env, grasp, grasp_yaw, hover=0.08, approach_tol=0.01, descend_tol=0.006, descend_speed=0.4, approach_timeout=80
        )
        if picking is not None:
            return picking
        gripper_yaw = wrist_yaw
        # The nut should now move with the fingers; if the grip site rose away from it, the grasp
        # missed or the nut slipped out: pick it up again.
        if self.phase in ("lift", "carry", "insert") and self._phase_steps > 4 and pos[2] - nut[2] > self.held_gap:
            self._start_over(f"nut lost in {self.phase}")
            return self.move(env, pos, grasp_yaw, _OPEN)
        if self.phase == "lift" and self.fault_at is not None and self._phase_steps == self.fault_at:
            self.fault_steps, self.fault_at = self.fault_length, None
        if self.place_yaw is None:
            # Choose once the nut is held: the nut's yaw must become a multiple of 90 degrees to slide
            # over the square peg; never let the handle point away from the robot (+x, beyond reach),
            # and keep the wrist within about +-90 degrees of its home yaw (joint 7 limit).
            rel = _wrap(nut_yaw - gripper_yaw)
            top = self.human_yaw_top if self.is_human else self.yaw_range[1]
            options = []
            for nut_target in (math.pi / 2, math.pi, -math.pi / 2):
                g = _wrap(nut_target - rel)
                for cand in (g, g + 2 * math.pi, g - 2 * math.pi):
                    if self.yaw_range[0] <= cand <= top:
                        options.append((abs(cand - gripper_yaw), cand))
            options.sort()
            # Style "human" may take the next orientation (a quarter turn more), if it is within reach.
            pick = 1 if self.is_human and self.next_place and len(options) > 1 and options[1][0] < 2.0 else 0
            self.place_yaw = options[pick][1] if options else gripper_yaw
        if self.phase == "lift":
            target = np.array([pos[0], pos[1], self.carry_height])
            if abs(pos[2] - self.carry_height) < 0.02:
                self._advance("carry")
            return self.move(env, target, self.place_yaw, _CLOSE)
        # Closed loop on the nut itself: move the gripper by the nut-to-peg error.
        to_peg = peg - nut
        if self.phase == "carry":
            target = pos + np.array([to_peg[0], to_peg[1], 0.0])
            target[2] = self.carry_height
            aligned = np.linalg.norm(to_peg[:2]) < 0.01 and abs(_wrap(gripper_yaw - self.place_yaw)) < 0.04
            if aligned or self._phase_steps > 150:
                self._advance("insert")
            return self.move(env, target, self.place_yaw, _CLOSE)
        if self.phase == "insert":
            target = pos + np.array([to_peg[0], to_peg[1], 0.0])
            target[2] = pos[2] - 0.03
            table_z = raw.table_offset[2]
            if nut[2] < table_z + 0.035:
                self._advance("release")
            elif self._phase_steps > 60:
                # Jammed on the peg's top or edge: rise to the carry height and align again.
                self.recoveries.append("jammed insertion")
                self._advance("lift")
            return self.move(env, target, self.place_yaw, _CLOSE, speed=0.5)
        if self.phase == "release":
            if self._phase_steps > 8:
                self._advance("retreat")
            return self.move(env, pos, self.place_yaw, _OPEN)
        target = np.array([pos[0], pos[1], self.carry_height])
        return self.move(env, target, self.place_yaw, _OPEN, speed=0.5)


class GateExpert(Expert):
    """The controlled task (``d3p_sim.gate``): drive straight right to the decision line, turn
    toward one of the two gates (drawn per episode, 50/50, whatever the start), drive through it
    to the goal and hold there. Action noise is added to the executed action only; jitter moves
    the decision line by up to ``jitter``."""

    phases = ("approach", "turn", "through", "hold")

    def reset(self, env: TaskEnv) -> None:
        from d3p_sim import gate

        self.gate_y = gate.GATE_Y * (1.0 if self.rng.random() < 0.5 else -1.0)
        self.decide_x = gate.DECIDE_X + float(self._jitter(1)[0])
        # In front of the gate, far enough out that the last stretch can correct the height in closed loop.
        self.mouth = np.array([gate.WALL_X - gate.WALL_HALF - 5 * gate.SPEED, self.gate_y])
        self._advance("approach")
        self.recoveries = []

    def command(self, env: TaskEnv) -> np.ndarray:
        from d3p_sim import gate

        pos = np.asarray(env.pos, dtype=np.float64)
        if self.phase == "approach" and pos[0] >= self.decide_x:
            self._advance("turn")
        if self.phase == "turn" and pos[0] >= self.mouth[0] - 0.5 * gate.SPEED:
            self._advance("through")
        if self.phase == "through" and pos[0] >= gate.GOAL_X + gate.SPEED:
            self._advance("hold")
        if self.phase == "approach":
            return np.array([1.0, 0.0])
        if self.phase == "turn":  # straight at the gate's mouth, at full speed on the longer axis
            d = self.mouth - pos
            return d / np.abs(d).max()
        if self.phase == "through":
            return np.array([1.0, np.clip((self.gate_y - pos[1]) / gate.SPEED, -1.0, 1.0)])
        return np.zeros(2)

    def act(self, env: TaskEnv) -> tuple[np.ndarray, np.ndarray]:
        clean = self.command(env)
        noisy = clean + self.rng.normal(0.0, self.config.action_noise, size=2) if self.config.action_noise > 0 else clean.copy()
        return clean, np.clip(noisy, -1.0, 1.0)


EXPERTS: dict[str, type[Expert]] = {"lift": LiftExpert, "can": CanExpert, "square": SquareExpert, "gate": GateExpert}


def make_expert(task: str, config: ExpertConfig | None = None, seed: int | None = None) -> Expert:
    """The scripted expert for a task."""
    if task not in EXPERTS:
        raise ValueError(f"no scripted expert for task {task!r}; known: {', '.join(EXPERTS)}")
    if config is not None and config.style == "human" and task == "gate":
        raise ValueError("style 'human' is for the robosuite tasks; gate's expert already draws its gate per episode")
    return EXPERTS[task](config, np.random.default_rng(seed))
