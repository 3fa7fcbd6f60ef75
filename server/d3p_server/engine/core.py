"""The engine core: the scheduler and the runners, one denoising step at a time. No threads, no I/O.

    plan = core.schedule()                # which rows of which policy step now (and which are dropped)
    outcome = core.execute(plan)          # the tensors: adaptor, one batched forward, per-row DDIM step
    answers = core.update(plan, outcome)  # every row that ended, with its chunk or its error

The engine process (``engine.process``) and the in-process engine (``engine.inprocess``) drive it
with the requests that arrive; tests drive it directly. It takes ``wire.messages.EngineRequest``
and answers ``wire.messages.ChunkResult``, the types the frontend sends and receives. Both ends are checked here: arriving observations are screened against each policy's
bound (``admit``), and a chunk with NaN or Inf becomes an error, so no answer carries one.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from d3p.v1 import modes

from ..wire.errors import Cancelled, DeadlineExceeded, Internal, InvalidArgument, Overloaded, ServerError
from ..wire.facts import PolicyFacts
from ..wire.logutil import RateLimitedLog
from ..wire.messages import ChunkResult, EngineRequest
from .metrics import EngineMetrics
from .runner import PolicyRunner
from .scheduler import NfeGovernor, Row, Scheduler, Status, StepOutcome, StepPlan

log = logging.getLogger("d3p.engine")
FLUSH_EVERY = 256  # engine steps between histogram flushes under continuous load


class EngineCore:
    def __init__(
        self,
        runners: dict[str, PolicyRunner],
        max_batch_size: int = 64,
        max_inflight: int = 256,
        metrics: EngineMetrics | None = None,
        slo_p99_ms: float | None = None,
        obs_bound: float = 20.0,
    ):
        if not runners:
            raise ValueError("an engine needs at least one policy")
        self.runners = runners
        self.facts = {n: PolicyFacts.from_manifest(n, r.manifest, obs_bound) for n, r in runners.items()}
        levels = max(r.num_levels for r in runners.values())
        self.governor = NfeGovernor(slo_p99_ms / 1000, levels, max_batch_size) if slo_p99_ms else None
        self.scheduler = Scheduler(max_batch_size, max_inflight, self.governor)
        self.metrics = metrics or EngineMetrics()
        self._limited = RateLimitedLog(log)
        # Histogram observations wait here until the driver calls flush_metrics (when idle, before
        # answering a metrics request, or every FLUSH_EVERY), so they stay off a request's path.
        self._steps: list[tuple[str, float, int]] = []
        self._done: list[tuple[str, str, int, float, float]] = []
        self._last_step_start: float | None = None

    # --- admission --------------------------------------------------------------------------------
    def admit(self, arrivals: list[EngineRequest]) -> list[ChunkResult]:
        """Admit requests that arrived together (each with its ``key`` and ``arrival``). Each
        policy's observations are screened in one vectorised pass (NaN, Inf, values outside the
        bound); returns the answer of every request refused, InvalidArgument or Overloaded (beyond
        the in-flight limit)."""
        refused: list[ChunkResult] = []
        by_policy: dict[str, list[EngineRequest]] = {}
        for req in arrivals:
            problem = self._misfit(req)
            if problem:
                refused.append(ChunkResult.failed(req, InvalidArgument("request", problem)))
            else:
                by_policy.setdefault(req.policy, []).append(req)
        for policy, items in by_policy.items():
            obs = np.frombuffer(b"".join([req.obs for req in items]), "<f4").reshape(len(items), -1)
            errors = self.facts[policy].bound.screen(obs)
            for i, req in enumerate(items):
                if i in errors:
                    refused.append(ChunkResult.failed(req, errors[i]))
                    continue
                try:
                    self.scheduler.add(self._row(req, obs[i]))
                except Overloaded as e:
                    refused.append(ChunkResult.failed(req, e))
                    continue
                self.metrics.child(self.metrics.inflight, policy).inc()
        return refused

    def _misfit(self, req: EngineRequest) -> str:
        """What makes a request unfit for its policy's tensors ("" if nothing): the frontend checked
        this already, but a process boundary is no reason to trust it."""
        runner = self.runners.get(req.policy)
        if runner is None:
            return f"no policy {req.policy!r}"
        if len(req.obs) != 4 * runner.obs_dim or req.mode not in modes.MODES or not 1 <= req.steps <= runner.num_levels:
            return f"observation of {len(req.obs)} bytes, mode {req.mode!r}, steps {req.steps} do not fit {req.policy}"
        why = modes.misfit(req.mode, runner.has_adaptor, runner.consistency)
        if why:
            return f"policy {req.policy}: {why}"
        return runner.prior_misfit(req.mode, req.prior)

    def _row(self, req: EngineRequest, obs: np.ndarray) -> Row:
        """The engine's row for an admitted request: built here, once."""
        return Row(
            key=req.key,
            policy=req.policy,
            mode=req.mode,
            steps=req.steps,
            top_level=self.runners[req.policy].num_levels,
            min_nfe=req.min_nfe,
            max_nfe=req.max_nfe,
            deadline=None if req.timeout_s is None else req.arrival + req.timeout_s,
            arrival=req.arrival,
            obs=obs,
            seed=req.seed,
            request_id=req.request_id or req.key,
            prior=req.prior,
        )

    def describe(self) -> tuple[dict[str, dict], dict[str, str]]:
        """Each policy's manifest and description: what the frontend builds its ``PolicyFacts`` from."""
        return {n: r.manifest for n, r in self.runners.items()}, {n: r.description for n, r in self.runners.items()}

    def cancel(self, policy: str, key: str) -> None:
        self.scheduler.cancel(policy, key)

    def has_work(self) -> bool:
        return self.scheduler.has_work()

    # --- the three verbs --------------------------------------------------------------------------
    def schedule(self) -> StepPlan:
        plan = self.scheduler.schedule()
        if self.governor is not None:
            self.metrics.nfe_cap.set(self.governor.active_cap)
        return plan

    def execute(self, plan: StepPlan) -> StepOutcome:
        for row in plan.dropped:
            self.runners[row.policy].forget([row.key])
        if not plan.rows:
            return StepOutcome(next_levels=[])
        assert plan.policy is not None
        t0 = time.perf_counter()
        outcome = self.runners[plan.policy].execute(plan)
        dt = time.perf_counter() - t0
        if self.governor is not None:
            # The latency objective needs the engine's whole cycle (step, admission, answers, time
            # spent waiting for a core), measured step start to step start while rows are in flight.
            cycle = t0 - self._last_step_start if self._last_step_start is not None else dt
            self.governor.observe_step(max(cycle, dt))
            self._last_step_start = t0
        self._steps.append((plan.policy, dt, len(plan.rows)))
        if outcome.error:
            log.error("step of %d rows of %s failed: %s", len(plan.rows), plan.policy, outcome.error)
        return outcome

    def update(self, plan: StepPlan, outcome: StepOutcome) -> list[ChunkResult]:
        ended = [(row, None) for row in plan.dropped]
        if plan.rows:
            ended += [(row, outcome.actions.get(row.key)) for row in self.scheduler.update(plan, outcome)]
        answers = [self._answer(row, actions, outcome.answers.get(row.key)) for row, actions in ended]
        if not self.scheduler.has_work():
            self._last_step_start = None  # idle next: the gap until the next step is not a cycle
        if len(self._steps) >= FLUSH_EVERY:
            self.flush_metrics()
        return answers

    def flush_metrics(self) -> None:
        """Observe the held step and answer histograms (step time, batch rows, latency, queue, NFE)."""
        m = self.metrics
        for policy, dt, rows in self._steps:
            m.child(m.engine_step, policy).observe(dt)
            m.child(m.batch_rows, policy).observe(rows)
        for done in self._done:
            m.observe_done(*done)
        self._steps.clear()
        self._done.clear()

    def _answer(self, row: Row, actions: np.ndarray | None, extra: dict | None = None) -> ChunkResult:
        """The answer of a row that ended. ``extra``: what its mode's hooks add (Falcon's trail)."""
        self.metrics.child(self.metrics.inflight, row.policy).dec()
        rid = row.request_id
        if row.status is Status.DONE and actions is None:
            row.status, row.error = Status.FAILED, "the runner returned no chunk for a finished row"
        if actions is not None and not np.isfinite(actions).all():
            # A robot must never receive a non-finite action: fail the row, never answer OK.
            self.metrics.nonfinite.labels(policy=row.policy).inc()
            self._limited.warning(
                f"nonfinite:{row.policy}", f"policy {row.policy} produced a non-finite action chunk; answered as an error"
            )
            row.status, row.error = Status.FAILED, f"policy {row.policy} produced a non-finite action chunk (NaN or Inf); it was not sent"
        error: ServerError | None = None
        if row.status is Status.EXPIRED:
            error = DeadlineExceeded(f"request {rid} passed its deadline after {row.nfe} denoising steps")
        elif row.status is Status.CANCELLED:
            error = Cancelled(f"request {rid} was cancelled")
        elif row.status is not Status.DONE:
            error = Internal(f"request {rid} failed: {row.error}")
        if error is not None:
            return ChunkResult(
                key=row.key, request_id=rid, policy=row.policy, mode=row.mode, status=error.status, message=str(error),
                nfe=row.nfe, levels=list(row.levels),
            )  # fmt: skip
        assert actions is not None
        runner = self.runners[row.policy]
        end = row.finished_at or time.monotonic()
        first = row.first_step or end
        chunk = np.ascontiguousarray(actions, dtype="<f4")
        result = ChunkResult(
            key=row.key,
            request_id=rid,
            policy=row.policy,
            mode=row.mode,
            actions=chunk.tobytes(),
            shape=(int(chunk.shape[0]), int(chunk.shape[1])),
            nfe=row.nfe,
            levels=list(row.levels),
            act_steps=runner.act_steps,
            checkpoint_digest=runner.digest,
            queue_ms=(first - row.arrival) * 1e3,
            compute_ms=(end - first) * 1e3,
            total_ms=(end - row.arrival) * 1e3,
            nfe_cap=row.cap_applied,
            **(extra or {}),
        )
        self._done.append((row.policy, row.mode, result.nfe, result.queue_ms / 1e3, result.total_ms / 1e3))
        return result
