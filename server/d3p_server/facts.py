"""What the request path needs to know about a policy, read from its manifest alone (no torch):
observation keys and shapes, the observation bound, levels, modes and the facts ``info`` reports.

The transports validate against these, so they never touch the engine's tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InvalidArgument


class ObservationBound:
    """The range of raw observations a policy accepts: after the checkpoint's own normalisation
    (quaternion sign canonicalisation, then min/max scaling to [-1, 1] of the training data) every
    value must lie within ±``bound``. Far outside the data a network's output is meaningless, and
    values near float32's limit overflow inside it to NaN actions; such requests are refused.

    Computed in float64 numpy from the normaliser's statistics, so the check runs on the
    transport's thread without torch and without overflowing.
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

    def normalized(self, flat: np.ndarray) -> np.ndarray:
        """flat (obs_dim,) float64 raw → the normalised values the network would see."""
        x = flat.copy()
        for a, b, ref in self.quats:
            if float(x[a:b] @ ref) < 0:
                x[a:b] = -x[a:b]
        with np.errstate(over="ignore", invalid="ignore"):
            return 2 * (x - self.lo) / self.scale - 1

    def check(self, flat: np.ndarray) -> None:
        """Raise InvalidArgument naming the first value outside the bound."""
        z = self.normalized(flat)
        bad = np.flatnonzero(~(np.abs(z) <= self.bound))
        if not len(bad):
            return
        i = int(bad[0])
        key, start = next((k, s.start) for k, s in self.slices.items() if s.start <= i < s.stop)
        lo = self.lo[i] + (1 - self.bound) * self.scale[i] / 2
        hi = self.lo[i] + (1 + self.bound) * self.scale[i] / 2
        raise InvalidArgument(
            f"observation[{key!r}]",
            f"element {i - start} = {flat[i]:.6g} is outside the range this policy accepts, [{lo:.6g}, {hi:.6g}] "
            f"({self.bound:g}× the half-range of its training data around its centre; server setting obs_bound)",
        )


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
    digest: str
    description: str
    bound: ObservationBound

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
            digest=manifest["weights"]["sha256"],
            description=description or prov.get("note") or f"{manifest['task']} policy, {prov.get('stage', 'unknown stage')}",
            bound=ObservationBound(manifest["normalization"], slices, obs_bound),
        )

    @property
    def default_mode(self) -> str:
        return "d3p" if self.has_adaptor else "fixed"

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
            "default_mode": self.default_mode,
            "checkpoint_digest": self.digest,
            "description": self.description,
        }
