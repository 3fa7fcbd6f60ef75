"""Transport-independent request handling: resolve the policy and mode, validate, submit, await.

gRPC and HTTP both call ``PolicyService.act`` with decoded observations, so their requests meet in
one engine and are batched together, and they report the same errors.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

import numpy as np

from d3p.v1.codec import clip

from .engine import ChunkResult, Engine, EngineRequest
from .errors import DeadlineExceeded, InvalidArgument, NotFound, Overloaded, Unavailable
from .runner import PolicyRunner
from .scheduler import QueueFull


class ObservationBound:
    """The range of raw observations a policy accepts: after the checkpoint's own normalisation
    (quaternion sign canonicalisation, then min/max scaling to [-1, 1] of the training data) every
    value must lie within ±``bound``. Far outside the data a network's output is meaningless, and
    values near float32's limit overflow inside it to NaN actions; such requests are refused.

    Computed in float64 numpy from the normaliser's statistics, so the check runs on the
    transport's thread without torch and without overflowing.
    """

    def __init__(self, runner: PolicyRunner, bound: float):
        n = runner.policy.normalizer
        self.bound = float(bound)
        self.lo = n.obs_min.cpu().numpy().astype(np.float64)
        hi = n.obs_max.cpu().numpy().astype(np.float64)
        self.scale = np.where(hi - self.lo > 1e-6, hi - self.lo, 1.0)
        self.quats = [(a, b, ref.cpu().numpy().astype(np.float64)) for (a, b), ref in zip(n.quat_slices, n.quat_refs)]
        spec = runner.policy.spec
        self.names = [(k, int(np.prod(spec.obs_shapes[k]))) for k in spec.obs_keys]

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
        key, start = self._locate(i)
        lo = self.lo[i] + (1 - self.bound) * self.scale[i] / 2
        hi = self.lo[i] + (1 + self.bound) * self.scale[i] / 2
        raise InvalidArgument(
            f"observation[{key!r}]",
            f"element {i - start} = {flat[i]:.6g} is outside the range this policy accepts, [{lo:.6g}, {hi:.6g}] "
            f"({self.bound:g}× the half-range of its training data around its centre; server setting obs_bound)",
        )

    def _locate(self, i: int) -> tuple[str, int]:
        start = 0
        for key, size in self.names:
            if i < start + size:
                return key, start
            start += size
        raise IndexError(i)


@dataclass
class Options:
    policy: str = ""
    mode: str = ""  # "", "d3p", "fixed"
    steps: int = 0
    max_nfe: int = 0
    min_nfe: int = 0
    seed: int | None = None
    request_id: str = ""


class PolicyService:
    def __init__(self, engine: Engine, default_policy: str, obs_bound: float = 20.0):
        if default_policy not in engine.runners:
            raise ValueError(f"default policy {default_policy!r} is not loaded; loaded: {sorted(engine.runners)}")
        self.engine = engine
        self.default_policy = default_policy
        self.accepting = True
        self.bounds = {name: ObservationBound(r, obs_bound) for name, r in engine.runners.items()}

    # --- policies ---------------------------------------------------------------------------------
    def runner(self, name: str) -> PolicyRunner:
        name = name or self.default_policy
        try:
            return self.engine.runners[name]
        except KeyError:
            raise NotFound(f"no policy named {clip(name)!r}; loaded: {', '.join(sorted(self.engine.runners))}") from None

    def labels(self, opts: Options | None) -> tuple[str, str]:
        """(policy, mode) metric labels for a request: only names of loaded policies and known
        modes, so a client cannot grow the label set."""
        if opts is None:
            return "", ""
        runner = self.engine.runners.get(opts.policy or self.default_policy)
        if runner is None:
            return "", ""
        mode = opts.mode or runner.default_mode
        return runner.name, mode if mode in ("d3p", "fixed") else ""

    def info(self, name: str = "") -> dict:
        r = self.runner(name)
        return {**r.info(), "is_default": r.name == self.default_policy}

    def list(self) -> list[dict]:
        return [self.info(n) for n in sorted(self.engine.runners)]

    # --- validation -------------------------------------------------------------------------------
    def validate(self, obs: dict[str, np.ndarray], opts: Options) -> EngineRequest:
        """Check a request against its policy; returns the engine's request or raises InvalidArgument."""
        runner = self.runner(opts.policy)
        spec = runner.policy.spec
        n = runner.num_levels
        mode = opts.mode or runner.default_mode
        if mode not in ("d3p", "fixed"):
            raise InvalidArgument("options.mode", f"must be 'd3p' or 'fixed', got {clip(mode)!r}")
        if mode == "d3p" and not runner.has_adaptor:
            raise InvalidArgument("options.mode", f"policy {runner.name!r} has no adaptor; use mode 'fixed'")
        steps = opts.steps or n
        if mode == "fixed" and not 1 <= steps <= n:
            raise InvalidArgument("options.steps", f"must be in 1..{n} for mode 'fixed', got {steps}")
        for name, v in (("options.max_nfe", opts.max_nfe), ("options.min_nfe", opts.min_nfe)):
            if not 0 <= v <= n:
                raise InvalidArgument(name, f"must be in 0..{n} (0 = no bound), got {v}")
        if opts.max_nfe and opts.min_nfe > opts.max_nfe:
            raise InvalidArgument("options.min_nfe", f"min_nfe {opts.min_nfe} exceeds max_nfe {opts.max_nfe}")
        if opts.seed is not None and not 0 <= opts.seed < 2**63:
            raise InvalidArgument("options.seed", "must be in [0, 2^63)")
        if len(opts.request_id) > 128:
            raise InvalidArgument("options.request_id", "at most 128 characters")
        unknown = sorted(set(obs) - set(spec.obs_keys))
        if unknown:
            raise InvalidArgument(f"observation[{clip(unknown[0])!r}]", f"unknown key; the policy takes {list(spec.obs_keys)}")
        parts = []
        for key in spec.obs_keys:
            if key not in obs:
                raise InvalidArgument(f"observation[{key!r}]", "missing")
            a = np.asarray(obs[key])
            want = tuple(spec.obs_shapes[key])
            if a.dtype not in (np.float32, np.float64):
                raise InvalidArgument(f"observation[{key!r}]", f"dtype must be float32 or float64, got {a.dtype}")
            if a.shape != want:
                raise InvalidArgument(f"observation[{key!r}]", f"shape must be {list(want)}, got {list(a.shape)}")
            if not np.all(np.isfinite(a)):
                raise InvalidArgument(f"observation[{key!r}]", "contains NaN or Inf")
            parts.append(a.astype(np.float64).ravel())
        flat = np.concatenate(parts)
        self.bounds[runner.name].check(flat)
        return EngineRequest(
            policy=runner.name,
            obs=flat.astype(np.float32),
            mode=mode,
            steps=steps if mode == "fixed" else n,
            min_nfe=opts.min_nfe,
            max_nfe=opts.max_nfe,
            seed=opts.seed,
            request_id=opts.request_id,
        )

    # --- the call ---------------------------------------------------------------------------------
    def shed(self, policy: str = "") -> None:
        """Refuse at once, before the request is decoded, when the server is draining or full.

        Under overload this keeps the cost of a refusal to a few attribute reads, so the engine
        thread keeps its share of the CPU and admitted requests keep their latency.
        """
        name = policy if policy in self.engine.runners else self.default_policy
        if not self.accepting:
            self.engine.metrics.rejected.labels(policy=name, reason="draining").inc()
            raise Unavailable("server is shutting down")
        if self.engine.full():
            self.engine.metrics.rejected.labels(policy=name, reason="queue_full").inc()
            raise Overloaded(f"server at its limit of {self.engine.scheduler.max_inflight} requests in flight")

    # --- the call -------------------------------------------------------------------------------
    async def act(self, obs: dict[str, np.ndarray], opts: Options, timeout_s: float | None = None) -> ChunkResult:
        """Validate, admit and await one chunk. Raises InvalidArgument, NotFound, Overloaded,
        DeadlineExceeded or Unavailable; a cancelled await frees the row."""
        if not self.accepting:
            raise Unavailable("server is shutting down")
        req = self.validate(obs, opts)
        if timeout_s is not None:
            if not math.isfinite(timeout_s) or timeout_s <= 0:
                raise DeadlineExceeded("deadline already passed on arrival")
            req.timeout_s = timeout_s
        try:
            key, fut = self.engine.submit(req)
        except QueueFull as e:
            self.engine.metrics.rejected.labels(policy=req.policy, reason="queue_full").inc()
            raise Overloaded(str(e)) from None
        try:
            return await fut  # ChunkResult, or the engine's DeadlineExceeded / Internal
        except asyncio.CancelledError:
            self.engine.cancel(req.policy, key)  # the caller went away: free its row
            raise
