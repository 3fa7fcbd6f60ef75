"""Demonstrations in robomimic's HDF5 layout, written and read with h5py.

Layout (robomimic's): ``data`` group with attribute ``env_args`` (JSON) and ``total``; one group
``data/demo_N`` per episode with ``obs/<key>`` (T, ...), ``actions`` (T, Da), ``rewards`` (T,),
``dones`` (T,), optionally ``states`` (T, S) for resets, and attribute ``num_samples``. Files made by
robomimic itself read the same way.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np


class DatasetError(ValueError):
    """A dataset file is missing, unreadable, or lacks a group or key it must have."""


@dataclass
class Episode:
    """One demonstration. obs maps each observation key to (T, ...)."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray  # (T, Da)
    rewards: np.ndarray  # (T,)
    dones: np.ndarray  # (T,)
    states: np.ndarray | None = None  # (T, S) flattened MuJoCo states, for resets only
    seed: int | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def flat_obs(self, keys: Iterable[str]) -> np.ndarray:
        """Observations concatenated in ``keys`` order: (T, obs_dim) float32."""
        return np.concatenate([self.obs[k].reshape(len(self), -1).astype(np.float32) for k in keys], axis=1)


def write_dataset(
    path: str | os.PathLike, episodes: list[Episode], env_args: dict[str, Any], extra_attrs: dict[str, Any] | None = None
) -> None:
    """Write episodes to ``path`` (via a temporary file, so an interrupted write leaves no partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".partial")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        total = 0
        for i, ep in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            og = g.create_group("obs")
            for k, v in ep.obs.items():
                og.create_dataset(k, data=v)
            g.create_dataset("actions", data=ep.actions.astype(np.float32))
            g.create_dataset("rewards", data=ep.rewards.astype(np.float32))
            g.create_dataset("dones", data=ep.dones.astype(np.int64))
            if ep.states is not None:
                g.create_dataset("states", data=ep.states)
            g.attrs["num_samples"] = len(ep)
            if ep.seed is not None:
                g.attrs["seed"] = ep.seed
            total += len(ep)
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(env_args)
        for k, v in (extra_attrs or {}).items():
            data.attrs[k] = json.dumps(v) if isinstance(v, (dict, list)) else v
    os.replace(tmp, path)


def _demo_sort_key(name: str) -> tuple[int, str]:
    tail = name.rsplit("_", 1)[-1]
    return (int(tail), name) if tail.isdigit() else (1 << 30, name)


def read_dataset(path: str | os.PathLike, obs_keys: Iterable[str]) -> tuple[list[Episode], dict[str, Any]]:
    """Read every ``data/demo_*`` of a robomimic-layout file. Returns (episodes, env_args).

    Raises DatasetError naming the file and the missing group or key.
    """
    path = Path(path)
    keys = list(obs_keys)
    if not path.is_file():
        raise DatasetError(f"dataset {path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"dataset {path} is not a readable HDF5 file: {e}") from None
    with f:
        if "data" not in f:
            raise DatasetError(f"dataset {path} has no 'data' group")
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"]) if "env_args" in data.attrs else {}
        names = sorted((n for n in data.keys() if n.startswith("demo")), key=_demo_sort_key)
        if not names:
            raise DatasetError(f"dataset {path} has no 'data/demo_*' groups")
        episodes = []
        for n in names:
            g = data[n]
            for req in ("actions", "obs"):
                if req not in g:
                    raise DatasetError(f"dataset {path}: 'data/{n}' has no '{req}'")
            for k in keys:
                if k not in g["obs"]:
                    raise DatasetError(f"dataset {path}: 'data/{n}/obs' has no key '{k}'")
            actions = np.asarray(g["actions"], dtype=np.float32)
            obs = {k: np.asarray(g["obs"][k]) for k in keys}
            for k, v in obs.items():
                if v.shape[0] != actions.shape[0]:
                    raise DatasetError(f"dataset {path}: 'data/{n}/obs/{k}' has {v.shape[0]} steps, 'actions' has {actions.shape[0]}")
            t = actions.shape[0]
            episodes.append(
                Episode(
                    obs=obs,
                    actions=actions,
                    rewards=np.asarray(g["rewards"], dtype=np.float32) if "rewards" in g else np.zeros(t, np.float32),
                    dones=np.asarray(g["dones"]) if "dones" in g else np.zeros(t, np.int64),
                    states=np.asarray(g["states"]) if "states" in g else None,
                    seed=int(g.attrs["seed"]) if "seed" in g.attrs else None,
                )
            )
    return episodes, env_args


def make_chunks(episodes: list[Episode], obs_keys: Iterable[str], horizon_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(obs_t, a_{t:t+Tp}) pairs for behaviour cloning; chunks past an episode's end repeat its last
    action. Returns obs (n, obs_dim) and chunks (n, Tp, Da), float32."""
    keys = list(obs_keys)
    all_obs, all_chunks = [], []
    for ep in episodes:
        obs = ep.flat_obs(keys)
        t = len(ep)
        idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon_steps)[None, :], t - 1)
        all_obs.append(obs)
        all_chunks.append(ep.actions[idx])
    return np.concatenate(all_obs).astype(np.float32), np.concatenate(all_chunks).astype(np.float32)
