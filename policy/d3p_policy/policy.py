"""A diffusion policy: base network, optional adaptor, schedule and normalisation in one object.

Both training (evaluation) and serving go through ``DiffusionPolicy.act``-level functions here, so
the served policy computes exactly what was trained.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from torch import nn

from d3p.v1 import modes

from .falcon import FalconConfig, FalconStream
from .networks import Adaptor, AdaptorConfig, DiffusionMLP, NetworkConfig
from .sampling import AdaptorStrides, ChainResult, FixedSteps, StrideRule, sample_chain
from .schedule import NoiseSchedule


class Normalizer(nn.Module):
    """Min/max scaling to [-1, 1] of observations and actions, with the dataset's statistics.

    Quaternion observations are sign-ambiguous (q and -q are one rotation) and simulators flip the
    sign freely, e.g. for a relative rotation near 180° where w ≈ 0. ``quat_slices`` names the
    quaternion slices of the flat observation; each is turned to the hemisphere of a reference
    quaternion (the data's principal direction), so one physical state has one encoding.
    """

    obs_min: torch.Tensor
    obs_max: torch.Tensor
    act_min: torch.Tensor
    act_max: torch.Tensor
    quat_refs: torch.Tensor

    def __init__(
        self,
        obs_min: np.ndarray,
        obs_max: np.ndarray,
        act_min: np.ndarray,
        act_max: np.ndarray,
        quat_slices: list[tuple[int, int]] | None = None,
        quat_refs: np.ndarray | None = None,
    ):
        super().__init__()
        for name, v in (("obs_min", obs_min), ("obs_max", obs_max), ("act_min", act_min), ("act_max", act_max)):
            self.register_buffer(name, torch.as_tensor(np.asarray(v, dtype=np.float32)))
        self.quat_slices = [(int(a), int(b)) for a, b in (quat_slices or [])]
        for a, b in self.quat_slices:
            if b - a != 4:
                raise ValueError(f"quaternion slice {a}:{b} is not 4 wide")
        refs = np.zeros((len(self.quat_slices), 4), np.float32) if quat_refs is None else np.asarray(quat_refs, np.float32)
        self.register_buffer("quat_refs", torch.as_tensor(refs.reshape(len(self.quat_slices), 4)))

    @staticmethod
    def _scale(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        # A constant dimension maps to 0 instead of dividing by zero.
        return torch.where(hi - lo > 1e-6, hi - lo, torch.ones_like(hi))

    def canonicalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, obs_dim) with every quaternion slice on its reference's hemisphere."""
        if not self.quat_slices:
            return obs
        obs = obs.clone()
        for (a, b), ref in zip(self.quat_slices, self.quat_refs):
            q = obs[:, a:b]
            sign = torch.where((q * ref).sum(-1, keepdim=True) < 0, -1.0, 1.0)
            obs[:, a:b] = q * sign
        return obs

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        obs = self.canonicalize_obs(obs)
        return 2 * (obs - self.obs_min) / self._scale(self.obs_min, self.obs_max) - 1

    def normalize_action(self, act: torch.Tensor) -> torch.Tensor:
        return 2 * (act - self.act_min) / self._scale(self.act_min, self.act_max) - 1

    def unnormalize_action(self, act: torch.Tensor) -> torch.Tensor:
        return (act + 1) / 2 * self._scale(self.act_min, self.act_max) + self.act_min

    def to_dict(self) -> dict:
        d: dict = {k: getattr(self, k).tolist() for k in ("obs_min", "obs_max", "act_min", "act_max")}
        d["obs_quat_slices"] = [list(s) for s in self.quat_slices]
        d["obs_quat_refs"] = self.quat_refs.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        lo, hi, alo, ahi = (np.asarray(d[k], dtype=np.float32) for k in ("obs_min", "obs_max", "act_min", "act_max"))
        slices = [(int(s[0]), int(s[1])) for s in d.get("obs_quat_slices", [])]
        refs = np.asarray(d["obs_quat_refs"], np.float32) if slices else None
        return cls(lo, hi, alo, ahi, quat_slices=slices, quat_refs=refs)

    @classmethod
    def fit(cls, obs: np.ndarray, actions: np.ndarray, quat_slices: list[tuple[int, int]] | None = None) -> Normalizer:
        """From a dataset: obs (n, obs_dim), actions (n, action_dim). Each quaternion slice's
        reference is the principal eigenvector of its second moment (sign-invariant mean)."""
        slices = list(quat_slices or [])
        refs = []
        for a, b in slices:
            q = obs[:, a:b].astype(np.float64)
            _, vecs = np.linalg.eigh(q.T @ q)
            ref = vecs[:, -1]
            refs.append(ref * (1.0 if ref[np.argmax(np.abs(ref))] > 0 else -1.0))
        probe = cls(obs.min(0), obs.max(0), actions.min(0), actions.max(0), slices, np.asarray(refs) if slices else None)
        canon = probe.canonicalize_obs(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        return cls(canon.min(0), canon.max(0), actions.min(0), actions.max(0), slices, np.asarray(refs) if slices else None)


@dataclass(frozen=True)
class PolicySpec:
    """What a policy consumes and produces; the contract the server validates requests against."""

    task: str
    obs_keys: tuple[str, ...]
    obs_shapes: dict[str, list[int]]
    action_dim: int
    horizon_steps: int  # Tp
    act_steps: int  # Ta

    @property
    def obs_dim(self) -> int:
        return int(sum(int(np.prod(self.obs_shapes[k])) for k in self.obs_keys))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["obs_keys"] = list(self.obs_keys)
        return d


def parse_sampler(text: str) -> tuple[str, int]:
    """'fixed:K' → ('fixed', K); 'cp:K' → ('cp', K); 'd3p' → ('d3p', 0); 'falcon:EPS[:KAPPA]' →
    ('falcon', 0) (its parameters: ``FalconConfig.parse``). Raises ValueError naming the bad part."""
    if text == "d3p":
        return "d3p", 0
    mode, _, steps = text.partition(":")
    if mode == "falcon":
        FalconConfig.parse(text)
        return "falcon", 0
    if mode not in ("fixed", "cp") or not steps.isdigit():
        raise ValueError(f"sampler must be 'fixed:K', 'cp:K' (K an integer), 'd3p' or 'falcon:EPS', got {text!r}")
    return mode, int(steps)


def sampler_misfit(mode: str, has_adaptor: bool, consistency: bool) -> str:
    """Why a policy cannot run a sampler mode ("" if it can): the mode table's rule
    (``d3p.v1.modes.misfit``), which the server and the SDK read too."""
    return modes.misfit(mode, has_adaptor, consistency)


def check_sampler(text: str, manifest: dict) -> tuple[str, int]:
    """Parse a sampler string and refuse one the checkpoint with this manifest cannot run (steps out
    of 1..N, or ``sampler_misfit``), with a ValueError that says why."""
    mode, steps = parse_sampler(text)
    num_levels = int(manifest.get("schedule", {}).get("num_levels", 10))
    if mode in ("fixed", "cp") and not 1 <= steps <= num_levels:
        raise ValueError(f"sampler {text!r}: K must be in 1..{num_levels}")
    why = sampler_misfit(mode, bool(manifest.get("adaptor")), bool(manifest.get("network", {}).get("consistency")))
    if why:
        raise ValueError(f"sampler {text!r}: {why}")
    return mode, steps


class DiffusionPolicy(nn.Module):
    """Base network + optional adaptor + normaliser + schedule."""

    def __init__(
        self,
        spec: PolicySpec,
        network: NetworkConfig,
        normalizer: Normalizer,
        schedule: NoiseSchedule | None = None,
        adaptor: AdaptorConfig | None = None,
    ):
        super().__init__()
        self.spec = spec
        self.schedule = schedule or NoiseSchedule()
        self.model = DiffusionMLP(network)
        self.normalizer = normalizer
        self.adaptor = Adaptor(adaptor) if adaptor is not None else None

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def with_adaptor(self, init_stride: float, init_log_std: float | None = None) -> DiffusionPolicy:
        """A copy of this policy's base network (spec, normaliser, schedule, weights) with a fresh
        stride adaptor whose initial mean stride is ``init_stride`` (1.5 keeps all N levels, the
        paper's c = N). Its weights are drawn from torch's global generator: seed it first."""
        spec = self.spec
        config = AdaptorConfig(
            spec.obs_dim, spec.action_dim, spec.horizon_steps, num_levels=self.schedule.num_levels, init_stride=init_stride
        )
        if init_log_std is not None:
            config = replace(config, init_log_std=init_log_std)
        policy = DiffusionPolicy(spec, self.model.config, self.normalizer, self.schedule, config)
        policy.model.load_state_dict(self.model.state_dict())
        return policy

    def stride_rule(self, sampler: str, generator: torch.Generator | None = None) -> StrideRule:
        """The rule for a sampler string ('fixed:K', 'cp:K' or 'd3p')."""
        mode, steps = parse_sampler(sampler)
        why = sampler_misfit(mode, self.adaptor is not None, self.model.config.consistency)
        if why:
            raise ValueError(why)
        if mode == "falcon":
            raise ValueError("sampler 'falcon' keeps a history of chains: sample it through DiffusionPolicy.stream")
        if mode == "d3p":
            assert self.adaptor is not None
            return AdaptorStrides(self.adaptor, deterministic=True, generator=generator)
        # cp:K is the fixed K-step grid walked by a network that reads its target level
        return FixedSteps(self.schedule, steps)

    @torch.inference_mode()
    def sample(
        self,
        obs: np.ndarray | torch.Tensor,
        sampler: str = "fixed:10",
        generator: torch.Generator | None = None,
        min_nfe: int = 0,
        max_nfe: int = 0,
    ) -> tuple[np.ndarray, ChainResult]:
        """Action chunks for raw observations (B, obs_dim). Returns (actions (B, Tp, Da) in env
        units, the chain result with NFE and levels). ``min_nfe`` / ``max_nfe``: 0 = no bound."""
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).to(self.device)
        if o.dim() != 2 or o.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs must have shape (B, {self.spec.obs_dim}), got {tuple(o.shape)}")
        on = self.normalizer.normalize_obs(o)
        rule = self.stride_rule(sampler, generator)
        chain = sample_chain(self.model, self.schedule, on, rule, eta=0.0, generator=generator, min_nfe=min_nfe, max_nfe=max_nfe)
        actions = self.normalizer.unnormalize_action(chain.actions.clamp(-1, 1))
        return actions.cpu().numpy(), chain

    def stream(self, sampler: str, generator: torch.Generator | None = None) -> Callable[[np.ndarray], tuple[np.ndarray, ChainResult]]:
        """A sampler for one stream of observations (an episode, a control loop): ``f(obs (1,
        obs_dim))`` → what ``sample`` returns. Every sampler but 'falcon' forgets each call; a
        'falcon' stream keeps the buffer of its earlier chains (``d3p_policy.falcon``)."""
        mode, _ = parse_sampler(sampler)
        if mode != "falcon":
            return lambda obs: self.sample(obs, sampler, generator=generator)
        why = sampler_misfit(mode, self.adaptor is not None, self.model.config.consistency)
        if why:
            raise ValueError(why)
        falcon = FalconStream(self.model, self.schedule, FalconConfig.parse(sampler), generator)

        @torch.inference_mode()
        def step(obs: np.ndarray) -> tuple[np.ndarray, ChainResult]:
            o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).to(self.device)
            if o.dim() != 2 or o.shape != (1, self.spec.obs_dim):
                raise ValueError(f"obs must have shape (1, {self.spec.obs_dim}), got {tuple(o.shape)}")
            chain = falcon(self.normalizer.normalize_obs(o))
            return self.normalizer.unnormalize_action(chain.actions.clamp(-1, 1)).cpu().numpy(), chain

        step.falcon = falcon  # type: ignore[attr-defined]  # its state, for inspection
        return step
