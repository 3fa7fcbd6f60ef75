"""Driving a robot from the server: a fixed-rate control loop with chunk prefetch.

A robot is anything with ``observe()`` and ``apply(action)`` (the ``Robot`` protocol). The loop
executes the first Ta actions of each chunk at the control rate and asks for the next chunk
``prefetch_steps`` before the current one runs out, with the freshest observation, so that the
network round trip overlaps motion and the robot does not wait. When a chunk is late anyway,
``on_late`` says what happens, and every late tick is counted:

- ``"wait"``: block until it arrives (the tick slips; the robot pauses),
- ``"hold"``: apply ``hold_action`` each tick until it arrives (for delta control: stay put),
- ``"repeat"``: re-apply the last action each tick until it arrives.

Implementing ``Robot`` for a Franka arm (e.g. with franky or libfranka + a Cartesian impedance
controller): ``observe()`` reads the state the policy was trained on, in its keys and units (for
the bundled policies: object pose from your perception, ``robot0_eef_pos`` in metres in the base
frame, ``robot0_eef_quat`` as x, y, z, w, ``robot0_gripper_qpos`` as the two finger positions);
``apply(action)`` turns the 7-vector into a Cartesian target — position delta ``action[:3] * 0.05``
m and axis-angle delta ``action[3:6] * 0.5`` rad relative to the current pose (robosuite's OSC_POSE
scaling), gripper closed when ``action[6] > 0`` — and returns at once; the loop owns the timing.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from .client import PolicyClient
from .types import ActResult


class Clock(Protocol):
    """Where the loop reads time, sleeps and waits for a chunk. The default is the real clock;
    tests pass a virtual one (with a matching executor) so timing logic runs deterministically."""

    def monotonic(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...

    def wait(self, future: Future) -> ActResult: ...


class Executor(Protocol):
    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future: ...

    def shutdown(self, wait: bool = True) -> None: ...


class RealClock:
    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)

    def wait(self, future: Future) -> ActResult:
        return future.result()


class Robot(Protocol):
    def observe(self) -> dict[str, np.ndarray]:
        """The current observation, one array per key of the policy's spec."""
        ...

    def apply(self, action: np.ndarray) -> None:
        """Send one action (Da,) to the robot; must return promptly."""
        ...


@dataclass
class ControlConfig:
    rate_hz: float | None = 20.0  # None: as fast as the robot and server allow (simulation)
    prefetch_steps: int = 1  # request the next chunk this many ticks before the current one ends
    on_late: Literal["wait", "hold", "repeat"] = "wait"
    hold_action: np.ndarray | None = None  # for on_late="hold"; default zeros with a closed-loop gripper
    act_options: dict[str, Any] = field(default_factory=dict)  # passed to client.act (mode, steps, ...)


@dataclass
class LoopStats:
    steps: int = 0
    chunks: int = 0
    late_ticks: int = 0  # ticks at which the next chunk had not arrived
    nfe: list[int] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    overruns: int = 0  # ticks that started later than their slot (the loop could not keep the rate)

    def summary(self) -> dict[str, float]:
        return {
            "steps": self.steps,
            "chunks": self.chunks,
            "late_ticks": self.late_ticks,
            "overruns": self.overruns,
            "nfe_mean": float(np.mean(self.nfe)) if self.nfe else 0.0,
            "latency_ms_p50": float(np.percentile(self.latency_ms, 50)) if self.latency_ms else 0.0,
            "latency_ms_p99": float(np.percentile(self.latency_ms, 99)) if self.latency_ms else 0.0,
        }


class ControlLoop:
    """Runs a ``Robot`` from a ``PolicyClient`` at a fixed rate."""

    def __init__(
        self,
        client: PolicyClient,
        robot: Robot,
        config: ControlConfig | None = None,
        clock: Clock | None = None,
        executor: Executor | None = None,
    ):
        self.client = client
        self.robot = robot
        self.config = config or ControlConfig()
        self.clock: Clock = clock or RealClock()
        if self.config.prefetch_steps < 0:
            raise ValueError("prefetch_steps must be >= 0")
        if self.config.on_late not in ("wait", "hold", "repeat"):
            raise ValueError(f"on_late must be 'wait', 'hold' or 'repeat', got {self.config.on_late!r}")
        self._pool: Executor = executor or ThreadPoolExecutor(max_workers=1, thread_name_prefix="d3p-prefetch")
        self._stop = threading.Event()

    def close(self) -> None:
        self._pool.shutdown(wait=True)

    def stop(self) -> None:
        """Ask a running loop to end after its current tick (from another thread)."""
        self._stop.set()

    def _request(self) -> Future:
        obs = self.robot.observe()
        return self._pool.submit(self.client.act, obs, **self.config.act_options)

    def run(self, max_steps: int, done: Callable[[], bool] | None = None) -> LoopStats:
        """Control for up to ``max_steps`` ticks, or until ``done()`` is true. Returns the stats."""
        cfg = self.config
        period = 1.0 / cfg.rate_hz if cfg.rate_hz else 0.0
        stats = LoopStats()
        pending: Future | None = self._request()
        chunk: list[np.ndarray] = []
        last_action: np.ndarray | None = None
        next_tick = self.clock.monotonic()
        self._stop.clear()
        while stats.steps < max_steps and not self._stop.is_set() and not (done and done()):
            if not chunk:
                assert pending is not None
                if not pending.done() and cfg.on_late != "wait" and last_action is not None:
                    stats.late_ticks += 1
                    hold = cfg.hold_action if cfg.on_late == "hold" else last_action
                    if hold is None:
                        hold = np.zeros_like(last_action)
                        hold[-1] = last_action[-1]  # keep the gripper as it is
                    self.robot.apply(hold)
                    stats.steps += 1
                    next_tick = self._sleep_until(next_tick, period, stats)
                    continue
                if not pending.done():
                    stats.late_ticks += 1 if stats.chunks else 0
                result: ActResult = self.clock.wait(pending)
                chunk = list(result.actions[: result.act_steps])
                stats.chunks += 1
                stats.nfe.append(result.nfe)
                stats.latency_ms.append(result.latency_ms)
                pending = None
            action = chunk.pop(0)
            self.robot.apply(action)
            last_action = action
            stats.steps += 1
            if pending is None and len(chunk) <= cfg.prefetch_steps:
                # The observation for the next chunk is taken now, while this chunk still runs.
                pending = self._request() if stats.steps < max_steps else None
            next_tick = self._sleep_until(next_tick, period, stats)
        if pending is not None:
            pending.cancel()
        return stats

    def _sleep_until(self, next_tick: float, period: float, stats: LoopStats) -> float:
        if period <= 0:
            return next_tick
        next_tick += period
        delay = next_tick - self.clock.monotonic()
        if delay > 0:
            self.clock.sleep(delay)
        else:
            stats.overruns += 1
            next_tick = self.clock.monotonic()  # do not try to catch up with a burst
        return next_tick


class RobosuiteRobot:
    """A simulated robot: a ``d3p_sim`` task environment behind the ``Robot`` protocol (``d3p-client[sim]``)."""

    def __init__(self, task: str, seed: int | None = None):
        from d3p_sim import make_env

        self.env = make_env(task)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.env.reset(seed=seed)
        self.ret = 0.0
        self.first_success: int | None = None

    def observe(self) -> dict[str, np.ndarray]:
        from d3p_sim import observation

        return observation(self.env.obs_dict)

    def apply(self, action: np.ndarray) -> None:
        _, reward, success = self.env.step(action)
        self.ret += reward
        if success and self.first_success is None:
            self.first_success = self.env.t - 1

    def close(self) -> None:
        self.env.close()


def run_episodes(
    client: PolicyClient,
    task: str,
    n: int,
    seed: int = 100_000,
    config: ControlConfig | None = None,
    horizon: int | None = None,
) -> list[dict[str, Any]]:
    """Run ``n`` simulated episodes of ``task`` through the server. One dict per episode: success,
    return, first success step, NFE and client-measured latency."""
    config = config or ControlConfig(rate_hz=None, prefetch_steps=0)
    robot = RobosuiteRobot(task, seed)
    loop = ControlLoop(client, robot, config)
    episodes = []
    try:
        for i in range(n):
            robot.reset(seed + i)
            t0 = time.perf_counter()
            stats = loop.run(horizon or robot.env.spec.horizon)
            s = stats.summary()
            episodes.append(
                {
                    "seed": seed + i,
                    "success": robot.first_success is not None,
                    "return": robot.ret,
                    "first_success_step": robot.first_success,
                    "wall_s": time.perf_counter() - t0,
                    **s,
                }
            )
    finally:
        loop.close()
        robot.close()
    return episodes
