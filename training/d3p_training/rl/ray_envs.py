"""Environments as Ray actors, stepped a whole action chunk at a time.

The learner holds the policy; each actor holds several ``TaskEnv``s and answers two calls: reset
them with given seeds, and execute one chunk of Ta actions in each. Rewards are summed over the
chunk (DPPO's aggregation), so a chunk step is one step of the outer MDP.

    RayVecEnv("square", n_envs=16, workers=2)                        # a local Ray, started here
    RayVecEnv("square", n_envs=64, workers=8, address="10.0.0.5:6379")  # an existing cluster

On a cluster every node needs this project installed as on the learner's machine. Actors are
spread over the nodes. If an actor dies (its node lost, its process killed), the call that needed
it raises ``EnvWorkerLost``: the episodes it held are gone, so the trainer replaces the actors
(``restart``) and redoes that iteration's rollout. Nothing from the broken rollout is used.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .vecenv import EnvWorkerLost, reset_envs, split_envs, step_chunks


class _EnvWorker:
    """One actor: ``count`` envs of one task. (Wrapped with ``ray.remote`` when first used.)"""

    def __init__(self, task: str, count: int):
        from d3p_sim import make_env

        self.envs = [make_env(task) for _ in range(count)]

    def where(self) -> tuple[str, int]:
        import ray

        return ray.get_runtime_context().get_node_id(), os.getpid()

    def reset(self, seeds: list[int]) -> np.ndarray:
        return reset_envs(self.envs, seeds)

    def step(self, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return step_chunks(self.envs, chunks)

    def close(self) -> None:
        for env in self.envs:
            env.close()


class RayVecEnv:
    """``n_envs`` environments of one task spread over ``workers`` Ray actors.

    ``address``: None starts a local Ray in this process (stopped again by ``close``); otherwise
    the address of a running cluster (``ray start --head``), or "auto"."""

    def __init__(self, task: str, n_envs: int, workers: int, address: str | None = None):
        self._slices = split_envs(n_envs, workers)  # refuses an impossible split before Ray starts
        import ray

        self.task, self.n_envs, self.workers = task, n_envs, workers
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        cpus = ray.cluster_resources().get("CPU", 1.0)
        # One core per actor where the cluster has them; fewer cores share (never left pending).
        self._cpus = min(1.0, cpus / workers)
        self._remote = ray.remote(num_cpus=self._cpus, max_restarts=0)(_EnvWorker)
        self._actors: list[Any] = []
        self.restart()

    def restart(self) -> None:
        """Replace every actor with a fresh one (after ``EnvWorkerLost``; episodes start over)."""
        import ray

        for a in self._actors:
            ray.kill(a)
        self._actors = [self._remote.options(scheduling_strategy="SPREAD").remote(self.task, s.stop - s.start) for s in self._slices]
        self._get([a.where.remote() for a in self._actors])  # constructed (envs made) before the first call

    def where(self) -> list[tuple[str, int]]:
        """(Ray node id, process id) of each actor."""
        return self._get([a.where.remote() for a in self._actors])

    def pids(self) -> list[int]:
        return [pid for _, pid in self.where()]

    def _get(self, refs: list) -> list:
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError, RayTaskError

        try:
            return ray.get(refs)
        except (RayActorError, ActorUnavailableError) as e:
            raise EnvWorkerLost(f"an environment worker of {self.task} died: {type(e).__name__}") from e
        except RayTaskError as e:
            raise RuntimeError(f"an environment worker of {self.task} failed:\n{e}") from None

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Start an episode in every env; ``seeds`` (n_envs,) fix the initial states. → obs (n_envs, obs_dim)."""
        return np.concatenate(self._get([a.reset.remote([int(x) for x in seeds[s]]) for a, s in zip(self._actors, self._slices)]))

    def step(self, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Execute one chunk (n_envs, Ta, Da) in every env. → (obs, reward summed over the chunk,
        whether the task was in success at any step of the chunk), each with n_envs rows."""
        chunks = np.asarray(chunks, dtype=np.float64)
        parts = self._get([a.step.remote(chunks[s]) for a, s in zip(self._actors, self._slices)])
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]))

    def close(self) -> None:
        import ray

        if not ray.is_initialized():
            return
        for a in self._actors:
            ray.kill(a)
        self._actors = []
        if self._owns_ray:
            ray.shutdown()

    def __enter__(self) -> RayVecEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
