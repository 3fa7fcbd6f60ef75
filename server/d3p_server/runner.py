"""The tensors of one engine step, for one loaded policy. Decides nothing about which rows run.

Everything numerical comes from ``d3p_policy``: the stride rules (adaptor, fixed grid), the NFE
bounds, the batched forward with a timestep per row and the per-row DDIM step. A served chunk for a
given seed therefore equals ``DiffusionPolicy.sample`` in-process.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from d3p_policy import AdaptorStrides, DiffusionPolicy, FixedSteps, bound_next_level, load_checkpoint, read_manifest
from d3p_policy.sampling import denoise_once, initial_noise

from .scheduler import StepOutcome, StepPlan


@dataclass
class PendingState:
    """What a row carries until the engine thread first touches it (handlers run no torch)."""

    obs: np.ndarray  # (obs_dim,) raw float32
    seed: int | None


@dataclass
class RowState:
    """A row's tensors, kept between steps."""

    obs: torch.Tensor  # (obs_dim,) normalised, on the runner's device
    x: torch.Tensor  # (Tp, Da) current chunk at the row's level


class PolicyRunner:
    """A loaded checkpoint and the functions the engine calls on its rows."""

    def __init__(self, name: str, checkpoint: str | Path, device: str = "cpu", description: str = ""):
        self.name = name
        self.checkpoint = Path(checkpoint)
        self.device = torch.device(device)
        self.manifest = read_manifest(self.checkpoint)
        self.policy: DiffusionPolicy = load_checkpoint(self.checkpoint, device=self.device)
        self.digest = self.manifest["weights"]["sha256"]
        prov = self.manifest.get("provenance", {})
        self.description = description or prov.get("note") or f"{self.manifest['task']} policy, {prov.get('stage', 'unknown stage')}"
        sched = self.policy.schedule
        self.num_levels = sched.num_levels
        self._tables = (sched.level_timesteps().to(self.device), sched.level_alpha_bars().to(self.device))
        self._fixed = {k: FixedSteps(sched, k) for k in range(1, sched.num_levels + 1)}
        self._adaptor = AdaptorStrides(self.policy.adaptor) if self.policy.adaptor is not None else None

    # --- facts ------------------------------------------------------------------------------------
    @property
    def has_adaptor(self) -> bool:
        return self.policy.adaptor is not None

    @property
    def adaptor_trained(self) -> bool:
        a = self.manifest.get("adaptor") or {}
        return bool(a.get("trained", False))

    @property
    def default_mode(self) -> str:
        return "d3p" if self.has_adaptor else "fixed"

    def info(self) -> dict:
        spec = self.policy.spec
        return {
            "name": self.name,
            "task": spec.task,
            "observation": [{"name": k, "shape": list(spec.obs_shapes[k]), "dtype": "float32"} for k in spec.obs_keys],
            "action": {"name": "actions", "shape": [spec.horizon_steps, spec.action_dim], "dtype": "float32"},
            "act_steps": spec.act_steps,
            "num_levels": self.num_levels,
            "has_adaptor": self.has_adaptor,
            "adaptor_trained": self.adaptor_trained,
            "default_mode": self.default_mode,
            "checkpoint_digest": self.digest,
            "description": self.description,
        }

    def manifest_json(self) -> str:
        return json.dumps(self.manifest)

    # --- per-row state ----------------------------------------------------------------------------
    @torch.inference_mode()
    def init_state(self, obs: np.ndarray, seed: int | None) -> RowState:
        """Normalise a flat observation (obs_dim,) and draw X^N from the request's seed."""
        gen = torch.Generator()
        if seed is None:
            gen.seed()
        else:
            gen.manual_seed(int(seed))
        spec = self.policy.spec
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).to(self.device)
        x = initial_noise(1, spec.horizon_steps, spec.action_dim, gen)[0].to(self.device)
        return RowState(obs=self.policy.normalizer.normalize_obs(o[None])[0], x=x)

    @torch.inference_mode()
    def final_actions(self, state: RowState) -> np.ndarray:
        """The clean chunk (Tp, Da) in environment units."""
        return self.policy.normalizer.unnormalize_action(state.x.clamp(-1, 1)[None])[0].cpu().numpy()

    # --- one step ---------------------------------------------------------------------------------
    @torch.inference_mode()
    def execute(self, plan: StepPlan) -> StepOutcome:
        """Adaptor (d3p rows) → next levels → bounds → one batched forward → per-row DDIM step."""
        rows = plan.rows
        try:
            for r in rows:
                if isinstance(r.state, PendingState):
                    r.state = self.init_state(r.state.obs, r.state.seed)
            states: list[RowState] = [r.state for r in rows]
            obs = torch.stack([s.obs for s in states])
            x = torch.stack([s.x for s in states])
            level = torch.tensor([r.level for r in rows], dtype=torch.int64, device=self.device)
            nxt = torch.empty_like(level)
            d3p = [i for i, r in enumerate(rows) if r.mode == "d3p"]
            if d3p:
                if self._adaptor is None:
                    raise RuntimeError(f"policy {self.name} has no adaptor")
                idx = torch.tensor(d3p, device=self.device)
                nxt[idx] = self._adaptor(obs[idx], x[idx], level[idx])
            for k in sorted({r.steps for r in rows if r.mode == "fixed"}):
                idx = torch.tensor([i for i, r in enumerate(rows) if r.mode == "fixed" and r.steps == k], device=self.device)
                nxt[idx] = self._fixed[k](obs[idx], x[idx], level[idx])
            nfe = torch.tensor([r.nfe for r in rows], dtype=torch.int64, device=self.device)
            mins = torch.tensor([r.min_nfe for r in rows], dtype=torch.int64, device=self.device)
            maxs = torch.tensor([r.max_nfe for r in rows], dtype=torch.int64, device=self.device)
            nxt = bound_next_level(level, nxt, nfe, mins, maxs)
            x_next = denoise_once(self.policy.model, self._tables, obs, x, level, nxt, eta=0.0)
            for i, s in enumerate(states):
                s.x = x_next[i]
            return StepOutcome(next_levels=nxt.tolist())
        except Exception as e:  # a bad batch fails its rows, never the engine
            return StepOutcome(next_levels=[], error=f"{type(e).__name__}: {e}")

    def warmup(self, batch_sizes: tuple[int, ...] = (1, 8, 64)) -> None:
        """Run the forward once per batch size so the first request pays no start-up cost."""
        spec = self.policy.spec
        with torch.inference_mode():
            for b in batch_sizes:
                x = torch.zeros(b, spec.horizon_steps, spec.action_dim, device=self.device)
                o = torch.zeros(b, spec.obs_dim, device=self.device)
                lv = torch.full((b,), self.num_levels, dtype=torch.int64, device=self.device)
                denoise_once(self.policy.model, self._tables, o, x, lv, lv - 1)
                if self._adaptor is not None:
                    self._adaptor(o, x, lv)
