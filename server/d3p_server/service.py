"""Transport-independent request handling: resolve the policy and mode, validate, submit, await.

gRPC and HTTP both call ``PolicyService.act`` with decoded observations, so their requests meet in
one engine and are batched together, and they report the same errors.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

import numpy as np

from .engine import ActRequest, ActResult, Engine, RequestFailed
from .runner import PolicyRunner
from .scheduler import QueueFull, Status


class InvalidArgument(ValueError):
    """A request that does not fit the policy. ``field`` names the offending field."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class NotFound(LookupError):
    pass


class Overloaded(RuntimeError):
    """Admission refused: too many requests in flight. Retry after ``retry_after_s``."""

    def __init__(self, message: str, retry_after_s: float = 0.05):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(TimeoutError):
    pass


class Unavailable(RuntimeError):
    """The server is draining (SIGTERM) and takes no new requests."""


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
    def __init__(self, engine: Engine, default_policy: str):
        if default_policy not in engine.runners:
            raise ValueError(f"default policy {default_policy!r} is not loaded; loaded: {sorted(engine.runners)}")
        self.engine = engine
        self.default_policy = default_policy
        self.accepting = True

    # --- policies ---------------------------------------------------------------------------------
    def runner(self, name: str) -> PolicyRunner:
        name = name or self.default_policy
        try:
            return self.engine.runners[name]
        except KeyError:
            raise NotFound(f"no policy named {name!r}; loaded: {', '.join(sorted(self.engine.runners))}") from None

    def info(self, name: str = "") -> dict:
        r = self.runner(name)
        return {**r.info(), "is_default": r.name == self.default_policy}

    def list(self) -> list[dict]:
        return [self.info(n) for n in sorted(self.engine.runners)]

    # --- validation -------------------------------------------------------------------------------
    def validate(self, obs: dict[str, np.ndarray], opts: Options) -> ActRequest:
        """Check a request against its policy; returns the engine's request or raises InvalidArgument."""
        runner = self.runner(opts.policy)
        spec = runner.policy.spec
        n = runner.num_levels
        mode = opts.mode or runner.default_mode
        if mode not in ("d3p", "fixed"):
            raise InvalidArgument("options.mode", f"must be 'd3p' or 'fixed', got {mode!r}")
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
            raise InvalidArgument(f"observation[{unknown[0]!r}]", f"unknown key; the policy takes {list(spec.obs_keys)}")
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
            parts.append(a.astype(np.float32).ravel())
        return ActRequest(
            policy=runner.name,
            obs=np.concatenate(parts),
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
        if not self.accepting:
            raise Unavailable("server is shutting down")
        if self.engine.full():
            name = policy if policy in self.engine.runners else self.default_policy
            self.engine.metrics.rejected.labels(policy=name, reason="queue_full").inc()
            raise Overloaded(f"server at its limit of {self.engine.scheduler.max_inflight} requests in flight")

    # --- the call -------------------------------------------------------------------------------
    async def act(self, obs: dict[str, np.ndarray], opts: Options, timeout_s: float | None = None) -> ActResult:
        """Validate, admit and await one chunk. Raises InvalidArgument, NotFound, Overloaded,
        DeadlineExceeded or Unavailable; a cancelled await frees the row."""
        if not self.accepting:
            raise Unavailable("server is shutting down")
        req = self.validate(obs, opts)
        if timeout_s is not None:
            if not math.isfinite(timeout_s) or timeout_s <= 0:
                self.engine.metrics.requests.labels(policy=req.policy, mode=req.mode, status=Status.EXPIRED.value).inc()
                raise DeadlineExceeded("deadline already passed on arrival")
            req.timeout_s = timeout_s
        try:
            key, fut = self.engine.submit(req)
        except QueueFull as e:
            self.engine.metrics.rejected.labels(policy=req.policy, reason="queue_full").inc()
            raise Overloaded(str(e)) from None
        try:
            return await fut
        except RequestFailed as e:
            if e.status is Status.EXPIRED:
                raise DeadlineExceeded(str(e)) from None
            raise
        except asyncio.CancelledError:
            self.engine.cancel(req.policy, key)  # the caller went away: free its row
            raise
