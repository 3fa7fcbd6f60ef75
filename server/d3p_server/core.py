"""The engine core: the scheduler and the runners, one denoising step at a time. No threads, no I/O.

    plan = core.schedule()                # which rows of which policy step now (and which are dropped)
    outcome = core.execute(plan)          # the tensors: adaptor, one batched forward, per-row DDIM step
    answers = core.update(plan, outcome)  # every row that ended, with its chunk or its error

Both drivers use it: ``Engine`` (a thread in the server process) and the engine process
(``engine_proc``), which feeds it rows from IPC. Each answer is checked here: a chunk with NaN or
Inf becomes an error, so no driver can send one.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from .errors import Cancelled, DeadlineExceeded, Internal, ServerError
from .logutil import RateLimitedLog
from .messages import ChunkResult, EngineRequest
from .metrics import Metrics
from .runner import PolicyRunner
from .scheduler import NfeGovernor, Row, Scheduler, Status, StepOutcome, StepPlan

log = logging.getLogger("d3p.engine")


@dataclass
class Answer:
    """A row that ended: exactly one of ``result`` and ``error`` is set."""

    row: Row
    result: ChunkResult | None = None
    error: ServerError | None = None


class EngineCore:
    def __init__(
        self,
        runners: dict[str, PolicyRunner],
        max_batch_size: int = 64,
        max_inflight: int = 256,
        metrics: Metrics | None = None,
        slo_p99_ms: float | None = None,
    ):
        if not runners:
            raise ValueError("an engine needs at least one policy")
        self.runners = runners
        levels = max(r.num_levels for r in runners.values())
        self.governor = NfeGovernor(slo_p99_ms / 1000, levels, max_batch_size) if slo_p99_ms else None
        self.scheduler = Scheduler(max_batch_size, max_inflight, self.governor)
        self.metrics = metrics or Metrics()
        self._limited = RateLimitedLog(log)

    # --- admission --------------------------------------------------------------------------------
    def row_for(self, key: str, req: EngineRequest, arrival: float) -> Row:
        """The scheduler's row for a validated request (``arrival``: time.monotonic() of arrival)."""
        return Row(
            key=key,
            policy=req.policy,
            mode=req.mode,
            steps=req.steps,
            top_level=self.runners[req.policy].num_levels,
            min_nfe=req.min_nfe,
            max_nfe=req.max_nfe,
            deadline=None if req.timeout_s is None else arrival + req.timeout_s,
            arrival=arrival,
            obs=req.obs,
            seed=req.seed,
            request_id=req.request_id or key,
        )

    def add(self, row: Row) -> None:
        """Admit a row; raises QueueFull beyond the in-flight limit."""
        self.scheduler.add(row)
        self.metrics.inflight.labels(policy=row.policy).inc()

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
            self.governor.observe_step(dt)
        self.metrics.engine_step.labels(policy=plan.policy).observe(dt)
        self.metrics.batch_rows.labels(policy=plan.policy).observe(len(plan.rows))
        if outcome.error:
            log.error("step of %d rows of %s failed: %s", len(plan.rows), plan.policy, outcome.error)
        return outcome

    def update(self, plan: StepPlan, outcome: StepOutcome) -> list[Answer]:
        ended = [(row, None) for row in plan.dropped]
        if plan.rows:
            ended += [(row, outcome.actions.get(row.key)) for row in self.scheduler.update(plan, outcome)]
        return [self._answer(row, actions) for row, actions in ended]

    def _answer(self, row: Row, actions: np.ndarray | None) -> Answer:
        self.metrics.inflight.labels(policy=row.policy).dec()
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
        if row.status is Status.EXPIRED:
            return Answer(row, error=DeadlineExceeded(f"request {rid} passed its deadline after {row.nfe} denoising steps"))
        if row.status is Status.CANCELLED:
            return Answer(row, error=Cancelled(f"request {rid} was cancelled"))
        if row.status is not Status.DONE:
            return Answer(row, error=Internal(f"request {rid} failed: {row.error}"))
        assert actions is not None
        runner = self.runners[row.policy]
        end = row.finished_at or time.monotonic()
        first = row.first_step or end
        result = ChunkResult(
            request_id=rid,
            policy=row.policy,
            mode=row.mode,
            actions=actions,
            nfe=row.nfe,
            levels=list(row.levels),
            act_steps=runner.act_steps,
            checkpoint_digest=runner.digest,
            queue_ms=(first - row.arrival) * 1e3,
            compute_ms=(end - first) * 1e3,
            total_ms=(end - row.arrival) * 1e3,
            nfe_cap=row.cap_applied,
        )
        self.metrics.observe_done(row.policy, row.mode, result.nfe, result.queue_ms / 1e3, result.total_ms / 1e3)
        return Answer(row, result=result)
