"""Per-mode engine hooks: what a mode that keeps state between steps adds to a runner's step, in
the shape of ``d3p_policy.sampling.StrideRule`` (a feature as a small policy object, not an ``if``
in the loop). A stateless mode (d3p, fixed, cp) needs none: its stride rule is all of it.

The runner keeps one hooks object per mode that has one (``runner.HOOKS``) and calls it

- ``misfit(prior)`` when a row of its mode is admitted: is the row's ``ModePrior`` usable?
- ``prepare(rows, obs, x)`` on the step where rows of its mode join: it may start them below the
  top level (and replace their noise in ``x``), returning their start levels;
- ``after_step(rows, x, next_levels)`` after each step, with its mode's rows only: what it keeps,
  and for a row that finished, what it adds to the answer (``ChunkResult`` fields);
- ``forget(keys)`` when rows end without finishing.
"""

from __future__ import annotations

from typing import Any

import torch


class ModeHooks:
    def __init__(self, runner: Any):
        """``runner``: the ``runner.PolicyRunner`` whose rows these hooks serve (its policy, device,
        level tables and noise generator); untyped here so that this module imports no runner."""
        self.runner = runner

    def misfit(self, prior: Any) -> str:
        """Why a row's prior is unusable ("" if it is)."""
        return ""

    def prepare(self, rows: list, obs: torch.Tensor, x: torch.Tensor) -> dict[str, int]:
        """``rows``: this mode's new rows; ``obs`` (n, obs_dim), ``x`` (n, Tp, Da) their tensors."""
        return {}

    def after_step(self, rows: list, x: torch.Tensor, next_levels: list[int]) -> dict[str, dict[str, Any]]:
        """``rows``: this mode's rows of the step; ``x`` (n, Tp, Da) the chunks they reached."""
        return {}

    def forget(self, keys: set[str]) -> None:
        pass
