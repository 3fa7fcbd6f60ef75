"""The tensors of one engine step, for one loaded policy. Decides nothing about which rows run.

Everything numerical comes from ``d3p_policy``: the stride rules (adaptor, fixed grid), the NFE
bounds, the batched forward with a timestep per row and the per-row DDIM step. A served chunk for a
given seed therefore equals ``DiffusionPolicy.sample`` in-process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from d3p_policy import AdaptorStrides, DiffusionPolicy, FixedSteps, bound_next_level, load_checkpoint, read_manifest
from d3p_policy.sampling import denoise_once, initial_noise

from .falcon import FalconHooks
from .modes import ModeHooks
from .scheduler import StepOutcome, StepPlan

# The modes that keep state between steps, and their hooks (engine/modes.py). Every other mode is
# its stride rule alone.
HOOKS: dict[str, type[ModeHooks]] = {"falcon": FalconHooks}


@dataclass
class RowState:
    """The tensors of a row that left the kept batch unfinished (another policy's rows or a higher
    priority took its place); it takes them back when it is planned again."""

    obs: torch.Tensor  # (obs_dim,) normalised, on the runner's device
    x: torch.Tensor  # (Tp, Da) current chunk at the row's level


@dataclass
class _Batch:
    """The stacked tensors of the last step's rows, kept while the same rows step again.

    A row's current chunk lives here while its id is in ``keys``, and in its ``RowState`` otherwise,
    so a step whose rows are the previous step's (the common case) stacks and splits nothing.
    """

    keys: tuple[str, ...]
    obs: torch.Tensor  # (B, obs_dim)
    x: torch.Tensor  # (B, Tp, Da)
    groups: list[tuple[Any, torch.Tensor | None]]  # (stride rule, row index or None = all rows)
    min_nfe: torch.Tensor | None  # (B,) int64; None when no row has an NFE bound
    max_nfe: torch.Tensor | None
    hooked: dict[str, list[int]]  # mode -> positions of its rows, for the modes with hooks


def _capped(max_nfe: int, cap: int) -> int:
    """A row's NFE bound under a cap (0 = none for either)."""
    if not cap:
        return max_nfe
    return cap if not max_nfe else min(max_nfe, cap)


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
        self.obs_dim = self.policy.spec.obs_dim  # computed once: the engine process checks every row against it
        self.tables = (sched.level_timesteps().to(self.device), sched.level_alpha_bars().to(self.device))
        self._fixed = {k: FixedSteps(sched, k) for k in range(1, sched.num_levels + 1)}
        self._adaptor = AdaptorStrides(self.policy.adaptor) if self.policy.adaptor is not None else None
        self._batch: _Batch | None = None
        # Every row between its first and last step, by key: None while its tensors live in the kept
        # batch (the common case), its own RowState while it is out of it.
        self._states: dict[str, RowState | None] = {}
        self.noise = torch.Generator().manual_seed(int.from_bytes(os.urandom(8), "little") >> 1)  # unseeded rows
        self.hooks: dict[str, ModeHooks] = {mode: cls(self) for mode, cls in HOOKS.items()}

    # --- facts ------------------------------------------------------------------------------------
    @property
    def has_adaptor(self) -> bool:
        return self.policy.adaptor is not None

    @property
    def consistency(self) -> bool:
        return self.policy.model.config.consistency

    @property
    def act_steps(self) -> int:
        return self.policy.spec.act_steps

    def prior_misfit(self, mode: str, prior) -> str:
        """What makes a row's mode state unfit for this policy ("" if nothing): a mode with hooks
        checks its own; a mode without takes none."""
        hooks = self.hooks.get(mode)
        if hooks is None:
            return f"mode {mode!r} takes no stream state" if prior is not None else ""
        return hooks.misfit(prior)

    # --- per-row state ----------------------------------------------------------------------------
    @torch.inference_mode()
    def init_states(self, rows: list) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalise the rows' flat observations (obs_dim,) together and draw each X^N: from the
        request's own seed when it has one (so a seeded request gets the chunk ``DiffusionPolicy.sample``
        gives for that seed), and in one draw for all unseeded rows otherwise.
        Returns (obs (n, obs_dim), x (n, Tp, Da)) on the runner's device."""
        spec = self.policy.spec
        raw = torch.as_tensor(np.stack([r.obs for r in rows]), dtype=torch.float32).to(self.device)
        obs = self.policy.normalizer.normalize_obs(raw)
        x = initial_noise(len(rows), spec.horizon_steps, spec.action_dim, self.noise)  # seeded rows overwritten below
        for i, r in enumerate(rows):
            if r.seed is not None:
                x[i] = initial_noise(1, spec.horizon_steps, spec.action_dim, torch.Generator().manual_seed(int(r.seed)))[0]
        return obs, x.to(self.device)

    @property
    def held_rows(self) -> int:
        """Rows whose tensors this runner keeps (admitted, not yet finished or dropped)."""
        return len(self._states)

    def forget(self, keys) -> None:
        """Drop the state of rows that will not step again (dropped, failed)."""
        keys = set(keys)
        for k in keys:
            self._states.pop(k, None)
        for hooks in self.hooks.values():
            hooks.forget(keys)

    # --- one step ---------------------------------------------------------------------------------
    @torch.inference_mode()
    def execute(self, plan: StepPlan) -> StepOutcome:
        """Adaptor (d3p rows) → next levels → bounds → one batched forward → per-row DDIM step.
        Rows that reach level 0 leave with their chunks in ``StepOutcome.actions``."""
        rows = plan.rows
        try:
            fresh = None
            starts: dict[str, int] = {}
            if plan.new:  # their tensors, batched, join this step's batch directly
                fresh = ([r.key for r in plan.new], *self.init_states(plan.new))
                starts = self._prepare(plan.new, fresh[1], fresh[2])
                for r in plan.new:
                    self._states[r.key] = None
            keys = tuple(r.key for r in rows)
            batch = self._batch
            if batch is None or batch.keys != keys:
                batch = self._batch = self._assemble(rows, fresh)
            level = torch.tensor([starts.get(r.key, r.level) for r in rows], dtype=torch.int64, device=self.device)
            nxt = self._propose(batch, level)
            min_nfe, max_nfe = batch.min_nfe, batch.max_nfe
            if any(r.nfe_cap for r in rows):  # the latency objective's cap, which changes step to step
                max_nfe = torch.tensor([_capped(r.max_nfe, r.nfe_cap) for r in rows], dtype=torch.int64, device=self.device)
                min_nfe = min_nfe if min_nfe is not None else torch.zeros_like(max_nfe)
            if min_nfe is not None and max_nfe is not None:
                nfe = torch.tensor([r.nfe for r in rows], dtype=torch.int64, device=self.device)
                nxt = bound_next_level(level, nxt, nfe, min_nfe, max_nfe)
            batch.x = denoise_once(self.policy.model, self.tables, batch.obs, batch.x, level, nxt, eta=0.0)
            next_levels = nxt.tolist()
            answers: dict[str, dict[str, Any]] = {}
            for mode, at in batch.hooked.items():
                answers.update(self.hooks[mode].after_step([rows[i] for i in at], batch.x[at], [next_levels[i] for i in at]))
            done = [i for i, j in enumerate(next_levels) if j == 0]
            finished: dict[str, np.ndarray] = {}
            if done:  # finished rows leave with their chunks, unnormalised together
                idx = torch.tensor(done, dtype=torch.int64, device=self.device)
                actions = self.policy.normalizer.unnormalize_action(batch.x[idx].clamp(-1, 1)).cpu().numpy()
                for n, i in enumerate(done):
                    finished[rows[i].key] = actions[n]
                    self._states.pop(rows[i].key, None)
            return StepOutcome(next_levels=next_levels, actions=finished, starts=starts, answers=answers)
        except Exception as e:  # a bad batch fails its rows, never the engine
            self._batch = None
            self.forget(r.key for r in rows)
            return StepOutcome(next_levels=[], error=f"{type(e).__name__}: {e}")

    def _prepare(self, new: list, obs: torch.Tensor, x: torch.Tensor) -> dict[str, int]:
        """Each hooked mode's new rows, with their tensors: the levels those hooks start them at."""
        starts: dict[str, int] = {}
        for mode, hooks in self.hooks.items():
            at = [i for i, r in enumerate(new) if r.mode == mode]
            if at:
                idx = torch.tensor(at, dtype=torch.int64, device=self.device)
                sub_x = x[idx]
                starts.update(hooks.prepare([new[i] for i in at], obs[idx], sub_x))
                x[idx] = sub_x  # a hook may have replaced a row's noise
        return starts

    def _propose(self, batch: _Batch, level: torch.Tensor) -> torch.Tensor:
        """Each row's next level from its stride rule (the adaptor, or the fixed-K grid)."""
        if len(batch.groups) == 1 and batch.groups[0][1] is None:
            return batch.groups[0][0](batch.obs, batch.x, level)
        nxt = torch.empty_like(level)
        for rule, idx in batch.groups:
            nxt[idx] = rule(batch.obs[idx], batch.x[idx], level[idx])
        return nxt

    def _assemble(self, rows: list, fresh: tuple[list[str], torch.Tensor, torch.Tensor] | None = None) -> _Batch:
        """Stack the planned rows' tensors: from the previous batch, this step's new rows (``fresh``:
        their keys and batched tensors), or a row's own ``RowState``. Rows of the previous batch that
        are not planned take theirs back.

        Everything is gathered with one concatenation and one index per tensor, so a step where
        rows join and leave costs a few tensor ops, not a few per row.
        """
        old = self._batch
        where = {k: i for i, k in enumerate(old.keys)} if old is not None else {}
        planned = {r.key for r in rows}
        if old is not None:
            for k, i in where.items():
                if k not in planned and k in self._states:
                    self._states[k] = RowState(obs=old.obs[i], x=old.x[i])  # leaves the batch unfinished (rare)
        obs_parts: list[torch.Tensor] = [old.obs] if old is not None and where else []
        x_parts: list[torch.Tensor] = [old.x] if old is not None and where else []
        base = len(where)
        if fresh is not None:
            where.update({k: base + i for i, k in enumerate(fresh[0])})
            obs_parts.append(fresh[1])
            x_parts.append(fresh[2])
            base += len(fresh[0])
        back_obs: list[torch.Tensor] = []
        back_x: list[torch.Tensor] = []
        index: list[int] = []
        for r in rows:
            pos = where.get(r.key)
            if pos is None:  # rejoins from its own state
                st = self._states[r.key]
                assert st is not None
                pos = base + len(back_obs)
                back_obs.append(st.obs)
                back_x.append(st.x)
                self._states[r.key] = None  # its tensors live in the batch again
            index.append(pos)
        if back_obs:
            obs_parts.append(torch.stack(back_obs))
            x_parts.append(torch.stack(back_x))
        if len(obs_parts) == 1 and index == list(range(obs_parts[0].shape[0])):
            obs, x = obs_parts[0], x_parts[0]  # the same rows in the same order
        else:
            idx = torch.tensor(index, dtype=torch.int64, device=self.device)
            obs, x = torch.cat(obs_parts)[idx], torch.cat(x_parts)[idx]
        modes: dict[Any, list[int]] = {}
        for i, r in enumerate(rows):
            rule: Any
            if r.mode == "d3p":
                if self._adaptor is None:
                    raise RuntimeError(f"policy {self.name} has no adaptor")
                rule = self._adaptor
            else:  # 'fixed'; 'cp', a consistency student's jumps along the same grid; 'falcon' (steps N: one level a step)
                rule = self._fixed[r.steps]
            modes.setdefault(rule, []).append(i)
        groups: list[tuple[Any, torch.Tensor | None]] = [
            (rule, None if len(ix) == len(rows) else torch.tensor(ix, device=self.device)) for rule, ix in modes.items()
        ]
        bounded = any(r.min_nfe or r.max_nfe for r in rows)
        return _Batch(
            keys=tuple(r.key for r in rows),
            obs=obs,
            x=x,
            groups=groups,
            min_nfe=torch.tensor([r.min_nfe for r in rows], dtype=torch.int64, device=self.device) if bounded else None,
            max_nfe=torch.tensor([r.max_nfe for r in rows], dtype=torch.int64, device=self.device) if bounded else None,
            hooked={m: [i for i, r in enumerate(rows) if r.mode == m] for m in self.hooks if any(r.mode == m for r in rows)},
        )

    def warmup(self, batch_sizes: tuple[int, ...] = (1, 8, 64)) -> None:
        """Run the forward once per batch size so the first request pays no start-up cost."""
        spec = self.policy.spec
        with torch.inference_mode():
            for b in batch_sizes:
                x = torch.zeros(b, spec.horizon_steps, spec.action_dim, device=self.device)
                o = torch.zeros(b, spec.obs_dim, device=self.device)
                lv = torch.full((b,), self.num_levels, dtype=torch.int64, device=self.device)
                denoise_once(self.policy.model, self.tables, o, x, lv, lv - 1)
                if self._adaptor is not None:
                    self._adaptor(o, x, lv)
