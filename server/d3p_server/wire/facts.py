"""What the request path needs to know about a policy, read from its manifest alone (no torch):
observation keys and shapes, the observation bound, levels, modes and the facts ``info`` reports.

The transports validate against these, so they never touch the engine's tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from d3p.v1 import modes
from d3p.v1 import policy_pb2 as pb

from .errors import InvalidArgument

FLOAT32 = pb.DTYPE_FLOAT32


class ObservationBound:
    """The range of raw observations a policy accepts: after the checkpoint's own normalisation
    (quaternion sign canonicalisation, then min/max scaling to [-1, 1] of the training data) every
    value must lie within ±``bound``. Far outside the data a network's output is meaningless, and
    values near float32's limit overflow inside it to NaN actions; such requests are refused.

    Computed in float64 numpy from the normaliser's statistics, so it needs no torch and cannot
    overflow. The engine screens every admitted row with it, one vectorised pass per batch of
    arrivals (``screen``); the frontend checks the requests it had to convert itself (float64, JSON).
    """

    def __init__(self, normalization: dict, obs_slices: dict[str, slice], bound: float):
        """``normalization``: the manifest's section (obs_min, obs_max, obs_quat_slices, obs_quat_refs)."""
        self.bound = float(bound)
        lo, hi = np.asarray(normalization["obs_min"], np.float32), np.asarray(normalization["obs_max"], np.float32)
        span = hi - lo  # as the torch normaliser computes it: in float32, constant dimensions scaled by 1
        self.lo = lo.astype(np.float64)
        self.scale = np.where(span > 1e-6, span, 1.0).astype(np.float64)
        refs = np.asarray(normalization.get("obs_quat_refs") or [], np.float32).astype(np.float64).reshape(-1, 4)
        self.quats = [(int(a), int(b), refs[i]) for i, (a, b) in enumerate(normalization.get("obs_quat_slices") or [])]
        self.slices = obs_slices
        self._mul, self._add = 2 / self.scale, -2 * self.lo / self.scale - 1

    def normalized(self, rows: np.ndarray) -> np.ndarray:
        """Raw flat observations (N, obs_dim) → the normalised values the network would see (float64)."""
        x = rows.astype(np.float64)
        for a, b, ref in self.quats:
            flip = x[:, a:b] @ ref < 0
            if flip.any():
                x[flip, a:b] *= -1
        with np.errstate(over="ignore", invalid="ignore"):
            x *= self._mul  # 2 (x - lo) / scale - 1, as one multiply and one add
            x += self._add
        return x

    def check(self, flat: np.ndarray) -> None:
        """Raise InvalidArgument naming the first value of one flat observation outside the bound."""
        for error in self.screen(flat.reshape(1, -1)).values():
            raise error

    def screen(self, rows: np.ndarray) -> dict[int, InvalidArgument]:
        """Check many flat observations at once, (N, obs_dim): {row index: its error} for the rows
        with a NaN or Inf or a value outside the bound. One vectorised pass, so the engine pays it
        per step, not per request."""
        within = np.abs(self.normalized(rows)) <= self.bound  # NaN compares false: caught here too
        if within.all():
            return {}
        bad = ~within
        return {int(n): self._error(rows[n].astype(np.float64), bad[n]) for n in np.flatnonzero(bad.any(axis=1))}

    def _error(self, flat: np.ndarray, bad: np.ndarray) -> InvalidArgument:
        finite = np.isfinite(flat)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            return InvalidArgument(f"observation[{self._key(i)[0]!r}]", "contains NaN or Inf")
        i = int(np.flatnonzero(bad)[0])
        key, start = self._key(i)
        lo = self.lo[i] + (1 - self.bound) * self.scale[i] / 2
        hi = self.lo[i] + (1 + self.bound) * self.scale[i] / 2
        return InvalidArgument(
            f"observation[{key!r}]",
            f"element {i - start} = {flat[i]:.6g} is outside the range this policy accepts, [{lo:.6g}, {hi:.6g}] "
            f"({self.bound:g}× the half-range of its training data around its centre; server setting obs_bound)",
        )

    def _key(self, i: int) -> tuple[str, int]:
        return next((k, s.start) for k, s in self.slices.items() if s.start <= i < s.stop)


@dataclass(frozen=True)
class PolicyFacts:
    name: str
    task: str
    obs_keys: tuple[str, ...]
    obs_shapes: dict[str, tuple[int, ...]]
    obs_slices: dict[str, slice]  # where each key lies in the flat observation
    obs_dim: int
    action_dim: int
    horizon_steps: int  # Tp
    act_steps: int  # Ta
    num_levels: int
    has_adaptor: bool
    adaptor_trained: bool
    consistency: bool  # a consistency student: its network reads the level it jumps to; mode 'cp' only
    digest: str
    description: str
    bound: ObservationBound
    float32_layout: dict[str, tuple[list[int], int]]  # key -> (shape, bytes) of a float32 tensor

    @classmethod
    def from_manifest(cls, name: str, manifest: dict[str, Any], obs_bound: float, description: str = "") -> PolicyFacts:
        spec = manifest["spec"]
        keys = tuple(spec["obs_keys"])
        shapes = {k: tuple(int(d) for d in spec["obs_shapes"][k]) for k in keys}
        slices, start = {}, 0
        for k in keys:
            size = math.prod(shapes[k])
            slices[k] = slice(start, start + size)
            start += size
        prov = manifest.get("provenance", {})
        adaptor = manifest.get("adaptor") or {}
        return cls(
            name=name,
            task=manifest["task"],
            obs_keys=keys,
            obs_shapes=shapes,
            obs_slices=slices,
            obs_dim=start,
            action_dim=int(spec["action_dim"]),
            horizon_steps=int(spec["horizon_steps"]),
            act_steps=int(spec["act_steps"]),
            num_levels=int(manifest["schedule"]["num_levels"]),
            has_adaptor=bool(adaptor),
            adaptor_trained=bool(adaptor.get("trained", False)),
            consistency=bool(manifest["network"].get("consistency", False)),
            digest=manifest["weights"]["sha256"],
            description=description or prov.get("note") or f"{manifest['task']} policy, {prov.get('stage', 'unknown stage')}",
            bound=ObservationBound(manifest["normalization"], slices, obs_bound),
            float32_layout={k: (list(shapes[k]), 4 * math.prod(shapes[k])) for k in keys},
        )

    def float32_observation(self, tensors) -> bytes | None:
        """The observation as the engine takes it (float32 little-endian, keys in the policy's order)
        when the request's tensors are exactly the spec's, in float32: a few comparisons and one
        join, no numpy. None for anything else; the caller then decodes the careful way, which
        converts float64 or names what is wrong."""
        layout = self.float32_layout
        if len(tensors) != len(layout):
            return None
        parts = {}
        for t in tensors:
            want = layout.get(t.name)
            if want is None or t.dtype != FLOAT32 or len(t.data) != want[1] or t.shape != want[0]:
                return None
            parts[t.name] = t.data
        if len(parts) != len(layout):  # a key given twice
            return None
        return b"".join([parts[k] for k in self.obs_keys])

    @property
    def default_mode(self) -> str:
        return modes.default_mode(self.has_adaptor, self.consistency)

    def mode_misfit(self, mode: str) -> str:
        """Why this policy cannot run ``mode`` ("" if it can): the mode table's rule."""
        why = modes.misfit(mode, self.has_adaptor, self.consistency)
        return f"policy {self.name!r}: {why}" if why else ""

    def info(self) -> dict:
        return {
            "name": self.name,
            "task": self.task,
            "observation": [{"name": k, "shape": list(self.obs_shapes[k]), "dtype": "float32"} for k in self.obs_keys],
            "action": {"name": "actions", "shape": [self.horizon_steps, self.action_dim], "dtype": "float32"},
            "act_steps": self.act_steps,
            "num_levels": self.num_levels,
            "has_adaptor": self.has_adaptor,
            "adaptor_trained": self.adaptor_trained,
            "consistency": self.consistency,
            "default_mode": self.default_mode,
            "checkpoint_digest": self.digest,
            "description": self.description,
        }
