"""Transport-independent request handling: the one envelope every transport's Act goes through.

``PolicyService.call`` counts the answer however it ends, checks the size limit, sheds load
before anything is decoded, calls the transport's decode, applies the deadline, admits the request
and awaits its chunk, and keeps the stream's mode state. A transport supplies only its decode (its
bytes to an ``EngineRequest``) and its encoding of the ``ChunkResult`` or the error, so requests
from every transport meet in one engine, are batched together and report the same errors.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from d3p.v1 import modes
from d3p.v1.codec import clip

from ..wire.client import EngineClient
from ..wire.errors import DeadlineExceeded, Internal, InvalidArgument, NotFound, Overloaded, ServerError, Unavailable, outcome_of
from ..wire.facts import PolicyFacts
from ..wire.messages import ChunkResult, EngineRequest
from .metrics import FrontendMetrics
from .streams import FalconHistory


@dataclass
class Options:
    policy: str = ""
    mode: str = ""  # "" (the policy's default) or a d3p.v1.modes name
    steps: int = 0
    max_nfe: int = 0
    min_nfe: int = 0
    seed: int | None = None
    request_id: str = ""
    falcon_epsilon: float = 0.0  # mode falcon: the selection threshold (RMS, normalised action units)
    falcon_kappa: float = 0.0  # mode falcon: the selection temperature; 0 = 1


@dataclass
class Answer:
    """One request while a transport answers it; its options, once parsed, name its metric labels."""

    options: Options | None = None


# A transport's decode: its request as the engine's, with the request's own timeout in seconds
# (None: the transport's default). It sets ``Answer.options`` as soon as it has them.
Decode = Callable[[Answer], Awaitable[tuple[EngineRequest, float | None]]]


class PolicyService:
    """Requests from every transport: validation against each policy's facts, admission, the await.

    ``policies`` are the loaded policies' facts (from their manifests); ``engine`` is either engine
    layout (``wire.client.EngineClient``), or a test's stand-in with ``submit``, ``cancel``, ``full``
    and ``max_inflight``.
    """

    def __init__(
        self,
        engine: EngineClient,
        default_policy: str,
        policies: dict[str, PolicyFacts],
        metrics: FrontendMetrics | None = None,
        max_request_bytes: int = 1 << 20,
    ):
        self.policies = policies
        if default_policy not in self.policies:
            raise ValueError(f"default policy {default_policy!r} is not loaded; loaded: {sorted(self.policies)}")
        self.engine = engine
        self.default_policy = default_policy
        self.metrics = metrics or FrontendMetrics()
        self.max_request_bytes = max_request_bytes
        self.accepting = True

    # --- policies ---------------------------------------------------------------------------------
    def facts(self, name: str) -> PolicyFacts:
        """The named policy (empty: the default), or NotFound."""
        name = name or self.default_policy
        try:
            return self.policies[name]
        except KeyError:
            raise NotFound(f"no policy named {clip(name)!r}; loaded: {', '.join(sorted(self.policies))}") from None

    def labels(self, opts: Options | None) -> tuple[str, str]:
        """(policy, mode) metric labels for a request: only names of loaded policies and known
        modes, so a client cannot grow the label set."""
        if opts is None:
            return "", ""
        facts = self.policies.get(opts.policy or self.default_policy)
        if facts is None:
            return "", ""
        mode = opts.mode or facts.default_mode
        return facts.name, mode if mode in modes.MODES else ""

    def info(self, name: str = "") -> dict:
        f = self.facts(name)
        return {**f.info(), "is_default": f.name == self.default_policy}

    def list(self) -> list[dict]:
        return [self.info(n) for n in sorted(self.policies)]

    # --- validation -------------------------------------------------------------------------------
    def request(self, f: PolicyFacts, obs: bytes, opts: Options, history: FalconHistory | None = None) -> EngineRequest:
        """The engine's request for policy ``f`` from a flat float32 observation and the options;
        raises InvalidArgument for an option out of range. Values are the engine's to screen.
        ``history``: the stream's Falcon history, which only a stream has (mode falcon needs it)."""
        n = f.num_levels
        name = opts.mode or f.default_mode
        mode = modes.MODES.get(name)
        if mode is None:
            raise InvalidArgument("options.mode", f"must be {modes.listed()}, got {clip(name)!r}")
        if why := f.mode_misfit(name):
            raise InvalidArgument("options.mode", why)
        steps = opts.steps or modes.default_steps(name, n)
        if mode.takes_steps and not 1 <= steps <= n:
            raise InvalidArgument("options.steps", f"must be in 1..{n} for mode {name!r}, got {steps}")
        if mode.needs_stream and history is None:
            raise InvalidArgument(
                "options.mode", f"mode {name!r} continues from the stream's earlier chains: use StreamAct or the openpi websocket"
            )
        if not mode.bounded and (opts.max_nfe or opts.min_nfe):
            raise InvalidArgument("options.max_nfe" if opts.max_nfe else "options.min_nfe", f"NFE bounds do not apply to mode {name!r}")
        prior = None
        if history is not None and mode.needs_stream:
            if not (math.isfinite(opts.falcon_epsilon) and opts.falcon_epsilon >= 0):
                raise InvalidArgument("options.falcon_epsilon", f"must be a number >= 0, got {opts.falcon_epsilon}")
            if not (math.isfinite(opts.falcon_kappa) and opts.falcon_kappa >= 0):
                raise InvalidArgument("options.falcon_kappa", f"must be a number > 0 (0 = 1), got {opts.falcon_kappa}")
            prior = history.prior(f.name, opts.falcon_epsilon, opts.falcon_kappa or 1.0)
        for field, v in (("options.max_nfe", opts.max_nfe), ("options.min_nfe", opts.min_nfe)):
            if not 0 <= v <= n:
                raise InvalidArgument(field, f"must be in 0..{n} (0 = no bound), got {v}")
        if opts.max_nfe and opts.min_nfe > opts.max_nfe:
            raise InvalidArgument("options.min_nfe", f"min_nfe {opts.min_nfe} exceeds max_nfe {opts.max_nfe}")
        if opts.seed is not None and not 0 <= opts.seed < 2**63:
            raise InvalidArgument("options.seed", "must be in [0, 2^63)")
        if len(opts.request_id) > 128:
            raise InvalidArgument("options.request_id", "at most 128 characters")
        return EngineRequest(
            policy=f.name,
            obs=obs,
            mode=name,
            steps=steps if mode.takes_steps else n,
            min_nfe=opts.min_nfe,
            max_nfe=opts.max_nfe,
            seed=opts.seed,
            request_id=opts.request_id,
            prior=prior,
        )

    def validate(self, obs: dict[str, np.ndarray], opts: Options, history: FalconHistory | None = None) -> EngineRequest:
        """Check decoded arrays (any float dtype, from JSON or a float64 tensor) against their policy,
        values included, and convert them to the engine's float32; raises InvalidArgument."""
        f = self.facts(opts.policy)
        req = self.request(f, b"", opts, history)  # the options first, as on the fast path
        if len(obs) != len(f.obs_keys) or any(k not in f.obs_slices for k in obs):
            unknown = sorted(k for k in obs if k not in f.obs_slices)
            if unknown:
                raise InvalidArgument(f"observation[{clip(unknown[0])!r}]", f"unknown key; the policy takes {list(f.obs_keys)}")
        flat = np.empty(f.obs_dim, np.float64)
        for key in f.obs_keys:
            a = obs.get(key)
            if a is None:
                raise InvalidArgument(f"observation[{key!r}]", "missing")
            a = np.asarray(a)
            want = f.obs_shapes[key]
            if a.dtype not in (np.float32, np.float64):
                raise InvalidArgument(f"observation[{key!r}]", f"dtype must be float32 or float64, got {a.dtype}")
            if a.shape != want:
                raise InvalidArgument(f"observation[{key!r}]", f"shape must be {list(want)}, got {list(a.shape)}")
            flat[f.obs_slices[key]] = a.ravel()
        f.bound.check(flat)  # here, in float64: a value that float32 cannot hold is named as such
        req.obs = flat.astype("<f4").tobytes()
        return req

    # --- the call ---------------------------------------------------------------------------------
    def shed(self, policy: str = "") -> None:
        """Refuse at once, before the request is decoded, when the server is draining or full.

        Under overload this keeps the cost of a refusal to a few attribute reads, so the engine
        thread keeps its share of the CPU and admitted requests keep their latency.
        """
        name = policy if policy in self.policies else self.default_policy
        if not self.accepting:
            self.metrics.rejected.labels(policy=name, reason="draining").inc()
            raise Unavailable("server is shutting down")
        if self.engine.full():
            self.metrics.rejected.labels(policy=name, reason="queue_full").inc()
            raise Overloaded(f"server at its limit of {self.engine.max_inflight} requests in flight")

    @contextmanager
    def answering(self, transport: str, what: str) -> Iterator[Answer]:
        """Count one answer of ``transport`` in ``d3p_requests_total``, however it ends.

        The status is ``ok``, the ServerError's own, ``cancelled``, or ``internal`` for a bug (any
        other exception), which is logged with its traceback to ``d3p.<transport>`` and re-raised as
        ``Internal``: every transport then answers a bug as it answers any ServerError, without its
        details. The labels come from ``Answer.options``, set by the transport once it has them.
        """
        answer = Answer()
        error: BaseException | None = None
        try:
            yield answer
        except (ServerError, asyncio.CancelledError) as e:
            error = e
            raise
        except Exception as e:
            logging.getLogger(f"d3p.{transport}").exception("%s failed", what)
            error = e
            raise Internal("internal error") from e
        finally:
            policy, mode = self.labels(answer.options)
            self.metrics.count(transport, policy, mode, outcome_of(error))

    def check_size(self, size: int) -> None:
        """Refuse a body over the limit (a declared length before reading it, or the body's own)."""
        if size > self.max_request_bytes:
            raise InvalidArgument("request", f"{size} bytes exceeds the limit of {self.max_request_bytes}")

    async def call(
        self,
        transport: str,
        decode: Decode,
        *,
        size: int | None = None,
        policy: str = "",
        default_timeout_s: float | None = None,
        history: FalconHistory | None = None,
    ) -> ChunkResult:
        """One Act call on any transport, the envelope written once: counted however it ends, the
        size limit (``size``: the body's bytes, when known before decoding), load shed before
        anything is decoded (``policy``: the name the request's path gives, for the label), the
        transport's ``decode``, the deadline (the request's own, else ``default_timeout_s``), the
        admission and the await, and the stream's mode state (``history``) kept from the answer."""
        with self.answering(transport, f"{transport} act") as answer:
            if size is not None:
                self.check_size(size)
            self.shed(policy)
            req, timeout_s = await decode(answer)
            result = await self.act(req, timeout_s=timeout_s if timeout_s is not None else default_timeout_s)
            if history is not None:
                history.record(result)
            return result

    async def act(self, req: EngineRequest, timeout_s: float | None = None) -> ChunkResult:
        """Admit and await one chunk. Raises Overloaded, DeadlineExceeded or Unavailable, or the
        engine's InvalidArgument (an observation value out of range), DeadlineExceeded or Internal;
        a cancelled await frees the row."""
        if not self.accepting:
            raise Unavailable("server is shutting down")
        if timeout_s is not None:
            if not math.isfinite(timeout_s) or timeout_s <= 0:
                raise DeadlineExceeded("deadline already passed on arrival")
            req.timeout_s = timeout_s
        try:
            key, fut = self.engine.submit(req)
        except Overloaded:
            self.metrics.rejected.labels(policy=req.policy, reason="queue_full").inc()
            raise
        try:
            return await fut  # ChunkResult, or the engine's DeadlineExceeded / Internal
        except asyncio.CancelledError:
            self.engine.cancel(req.policy, key)  # the caller went away: free its row
            raise
