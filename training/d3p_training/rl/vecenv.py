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


def _worker(conn: Connection, task: str, count: int) -> None:
    from d3p_client.sim import TaskEnv

    try:
        envs = [TaskEnv(task) for _ in range(count)]
        conn.send(("ok", None))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            cmd, arg = conn.recv()
        except EOFError:
            return
        try:
            if cmd == "reset":
                conn.send(("ok", np.stack([env.reset(seed=int(s)) for env, s in zip(envs, arg)])))
            elif cmd == "step":
                obs, rew, succ = [], [], []
                for env, chunk in zip(envs, arg):
                    total, any_success = 0.0, False
                    for a in chunk:
                        o, r, s = env.step(a)
                        total += r
                        any_success |= s
                    obs.append(o)
                    rew.append(total)
                    succ.append(any_success)
                conn.send(("ok", (np.stack(obs), np.asarray(rew), np.asarray(succ))))
            elif cmd == "close":
                for env in envs:
                    env.close()
                conn.send(("ok", None))
                return
            else:
                conn.send(("error", f"unknown command {cmd!r}"))
        except Exception:
            conn.send(("error", traceback.format_exc()))


class VecEnv:
    """``n_envs`` environments of one task spread over ``workers`` processes."""

    def __init__(self, task: str, n_envs: int, workers: int):
        if not 1 <= workers <= n_envs:
            raise ValueError(f"need 1 <= workers <= n_envs, got workers={workers}, n_envs={n_envs}")
        self.task, self.n_envs = task, n_envs
        ctx = mp.get_context("spawn")
        sizes = [n_envs // workers + (1 if i < n_envs % workers else 0) for i in range(workers)]
        self._slices: list[slice] = []
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        start = 0
        for i, size in enumerate(sizes):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, task, size), name=f"d3p-env-{i}", daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
            self._slices.append(slice(start, start + size))
            start += size
        for i in range(workers):
            self._answer(i)

    def _answer(self, i: int) -> Any:
        try:
            status, value = self._conns[i].recv()
        except EOFError:
            raise RuntimeError(f"environment worker {i} died (exit code {self._procs[i].exitcode})") from None
        if status != "ok":
            raise RuntimeError(f"environment worker {i} failed:\n{value}")
        return value

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Start an episode in every env; ``seeds`` (n_envs,) fix the initial states. → obs (n_envs, obs_dim)."""
        for c, s in zip(self._conns, self._slices):
            c.send(("reset", [int(x) for x in seeds[s]]))
        return np.concatenate([self._answer(i) for i in range(len(self._conns))])

    def step(self, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Execute one chunk (n_envs, Ta, Da) in every env. → (obs, reward summed over the chunk,
        whether the task was in success at any step of the chunk), each with n_envs rows."""
        for c, s in zip(self._conns, self._slices):
            c.send(("step", np.asarray(chunks[s], dtype=np.float64)))
        parts = [self._answer(i) for i in range(len(self._conns))]
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]))

    def close(self) -> None:
        for i, c in enumerate(self._conns):
            try:
                c.send(("close", None))
                self._answer(i)
            except (OSError, RuntimeError, BrokenPipeError):
                pass
        for p in self._procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()

    def __enter__(self) -> VecEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
