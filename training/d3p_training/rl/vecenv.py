"""Environments in worker processes, stepped a whole action chunk at a time.

The learner holds the policy; each worker process holds several ``TaskEnv``s and answers two
commands: reset them with given seeds, and execute one chunk of Ta actions in each. Rewards are
summed over the chunk (DPPO's aggregation), so a chunk step is one step of the outer MDP.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from multiprocessing.connection import Connection
from typing import Any

import numpy as np


def split_envs(n_envs: int, workers: int) -> list[slice]:
    """Which envs each worker holds: contiguous, sizes differing by at most one."""
    if not 1 <= workers <= n_envs:
        raise ValueError(f"need 1 <= workers <= n_envs, got workers={workers}, n_envs={n_envs}")
    sizes = [n_envs // workers + (1 if i < n_envs % workers else 0) for i in range(workers)]
    starts = np.cumsum([0, *sizes])
    return [slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])]


def reset_envs(envs: list, seeds: list[int]) -> np.ndarray:
    """Start an episode in each env with its seed. → obs (len(envs), obs_dim)."""
    return np.stack([env.reset(seed=int(s)) for env, s in zip(envs, seeds)])


def step_chunks(envs: list, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Execute one chunk of actions in each env (what every worker does, on either backend).
    → (obs after the chunk, reward summed over it, whether the task was in success at any step)."""
    obs, rew, succ = [], [], []
    for env, chunk in zip(envs, chunks):
        total, any_success = 0.0, False
        for a in chunk:
            o, r, s = env.step(a)
            total += r
            any_success |= s
        obs.append(o)
        rew.append(total)
        succ.append(any_success)
    return np.stack(obs), np.asarray(rew), np.asarray(succ)


def _worker(conn: Connection, task: str, count: int) -> None:
    try:
        _serve(conn, task, count)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return  # the parent closed its end or died: there is no one left to answer


def _serve(conn: Connection, task: str, count: int) -> None:
    from d3p_sim import make_env

    try:
        envs = [make_env(task) for _ in range(count)]
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ok", None))
    while True:
        cmd, arg = conn.recv()
        conn.send(_answer(envs, cmd, arg))
        if cmd == "close":
            return


def _answer(envs: list[Any], cmd: str, arg: Any) -> tuple[str, Any]:
    """One command of the worker protocol → ("ok", result) or ("error", what went wrong)."""
    try:
        if cmd == "reset":
            return "ok", reset_envs(envs, arg)
        if cmd == "step":
            return "ok", step_chunks(envs, arg)
        if cmd == "close":
            for env in envs:
                env.close()
            return "ok", None
        return "error", f"unknown command {cmd!r}"
    except Exception:
        return "error", traceback.format_exc()


class EnvWorkerLost(RuntimeError):
    """An environment worker died mid-rollout: the episodes it held are gone, so the rollout must be
    redone (the trainer calls ``restart`` and collects the iteration again)."""


class VecEnv:
    """``n_envs`` environments of one task spread over ``workers`` processes (``ray_envs.RayVecEnv``
    is the same over Ray actors)."""

    def __init__(self, task: str, n_envs: int, workers: int):
        self._slices = split_envs(n_envs, workers)  # refuses an impossible split before anything starts
        self.task, self.n_envs, self.workers = task, n_envs, workers
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        self.restart()

    def restart(self) -> None:
        """Replace every worker process with a fresh one (after ``EnvWorkerLost``; episodes start over)."""
        for p in self._procs:
            if p.is_alive():
                p.kill()
            p.join(timeout=10)
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for i, s in enumerate(self._slices):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, self.task, s.stop - s.start), name=f"d3p-env-{i}", daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        for i in range(len(self._slices)):
            self._answer(i)

    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def _answer(self, i: int) -> Any:
        try:
            status, value = self._conns[i].recv()
        except (EOFError, ConnectionResetError):
            self._procs[i].join(timeout=1)
            raise EnvWorkerLost(f"environment worker {i} died (exit code {self._procs[i].exitcode})") from None
        if status != "ok":
            raise RuntimeError(f"environment worker {i} failed:\n{value}")
        return value

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Start an episode in every env; ``seeds`` (n_envs,) fix the initial states. → obs (n_envs, obs_dim)."""
        for i, (c, s) in enumerate(zip(self._conns, self._slices)):
            self._send(i, c, ("reset", [int(x) for x in seeds[s]]))
        return np.concatenate([self._answer(i) for i in range(len(self._conns))])

    def step(self, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Execute one chunk (n_envs, Ta, Da) in every env. → (obs, reward summed over the chunk,
        whether the task was in success at any step of the chunk), each with n_envs rows."""
        for i, (c, s) in enumerate(zip(self._conns, self._slices)):
            self._send(i, c, ("step", np.asarray(chunks[s], dtype=np.float64)))
        parts = [self._answer(i) for i in range(len(self._conns))]
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]))

    def _send(self, i: int, conn: Connection, msg: tuple) -> None:
        try:
            conn.send(msg)
        except (BrokenPipeError, ConnectionResetError):
            raise EnvWorkerLost(f"environment worker {i} died (exit code {self._procs[i].exitcode})") from None

    def close(self) -> None:
        for i, c in enumerate(self._conns):
            try:
                c.send(("close", None))
                self._answer(i)
            except (OSError, RuntimeError):  # EnvWorkerLost included: it is gone already
                pass
        for p in self._procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()

    def __enter__(self) -> VecEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
