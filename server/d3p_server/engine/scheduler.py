"""Which rows run in the next denoising step. No tensors, no model: testable on its own.

The engine runs denoising *steps*, not requests (DESIGN §4). Each ``Row`` is one request's
denoising chain: its current level, the NFE it has spent and the levels it visited. One iteration
is three verbs, as in vLLM's engine core:

    plan = scheduler.schedule()           # which rows of which policy step now
    result = runner.execute(plan)         # tensors: adaptor, one batched forward, per-row DDIM step
    finished = scheduler.update(plan, result)

Rows join the running set the moment they are added and leave it the step they reach level 0, so
no row waits for a batch to fill or for another row's longer chain.
"""

from __future__ import annotations

import itertools
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from ..wire.errors import Overloaded


class Status(StrEnum):
    RUNNING = "running"
    DONE = "ok"
    EXPIRED = "deadline_exceeded"
    CANCELLED = "cancelled"
    FAILED = "error"


@dataclass
class Row:
    """One request's chain as the scheduler sees it."""

    key: str  # the engine's unique key for the row (not the client's request_id)
    policy: str
    mode: str  # a d3p.v1.modes name
    steps: int  # K for fixed and cp modes
    top_level: int  # N of the policy
    min_nfe: int = 0
    max_nfe: int = 0
    deadline: float | None = None  # time.monotonic() after which the row is dropped
    arrival: float = field(default_factory=time.monotonic)
    seq: int = 0  # arrival order, set by the scheduler
    level: int = -1  # set to top_level on admission
    nfe: int = 0
    levels: list[int] = field(default_factory=list)
    first_step: float | None = None
    finished_at: float | None = None
    status: Status = Status.RUNNING
    cancelled: bool = False
    error: str | None = None
    obs: Any = None  # the raw observation (obs_dim,): request data the runner reads on the first step
    seed: int | None = None  # seeds the row's initial noise; None = drawn with the batch
    request_id: str = ""  # the client's id, echoed in the answer
    nfe_cap: int = 0  # the latency objective's cap on this d3p row's NFE now (0 = none)
    cap_applied: int = 0  # the lowest cap applied over the chain, echoed in the answer (0 = none)
    prior: Any = None  # the stream's mode state (wire.messages.ModePrior), read by the mode's hooks on the first step

    def __post_init__(self) -> None:
        if self.level < 0:
            self.level = self.top_level
        if not self.levels:
            self.levels = [self.top_level]


@dataclass
class StepPlan:
    """One engine iteration: the rows of one policy that take a denoising step together."""

    policy: str | None
    rows: list[Row]
    dropped: list[Row]  # rows that expired or were cancelled; answered without a step
    new: list[Row] = field(default_factory=list)  # rows of ``rows`` taking their first step


@dataclass
class StepOutcome:
    """What the runner computed: each planned row's next level (same order as plan.rows), and the
    chunk of every row that reached level 0, by key."""

    next_levels: list[int]
    error: str | None = None  # a failed forward fails the planned rows, not the engine
    actions: dict[str, Any] = field(default_factory=dict)  # key -> (Tp, Da) chunk in environment units
    # Rows on their first step that a mode's hooks started below the top level (Falcon's selection;
    # the top level when nothing qualified): the level, and that the start cost one evaluation
    starts: dict[str, int] = field(default_factory=dict)
    answers: dict[str, dict[str, Any]] = field(default_factory=dict)  # finished rows: what their mode adds to the answer


class NfeGovernor:
    """Load-adaptive NFE: the cap on d3p rows' NFE that keeps a new request's predicted latency
    within the latency objective (``--slo-p99-ms``), applied before admission control rejects anything.

    Control law, evaluated before every engine step:

        predicted latency at cap c:  T(c) = q + c · ⌈R / B⌉ · P · s
        cap = the largest c in 1..N with T(c) ≤ headroom · SLO   (no cap when c = N fits)

    with s the moving average of the engine's cycle (one step start to the next while rows are in
    flight: the step itself, admission, answers, and any time the engine process waited for a
    core), q the moving average of a new row's wait from arrival to its first step, R the rows in
    flight, B the batch size and P the policies with rows (they take turns). The cap falls at once and rises by at most one level
    per ``rise_interval_s``, so a burst is met within a step and recovery does not oscillate. Only
    d3p rows are capped, never below a row's own ``min_nfe`` nor above its ``max_nfe``; fixed-K rows
    keep their K. The clock is injectable so the law is tested without timing.
    """

    def __init__(
        self,
        slo_s: float,
        num_levels: int,
        max_batch_size: int,
        headroom: float = 0.8,
        smoothing: float = 0.2,
        rise_interval_s: float = 0.05,
        clock=time.monotonic,
    ):
        if slo_s <= 0:
            raise ValueError("the latency objective must be positive")
        self.slo_s, self.num_levels, self.max_batch_size = slo_s, num_levels, max_batch_size
        self.headroom, self.smoothing, self.rise_interval_s, self.clock = headroom, smoothing, rise_interval_s, clock
        self.step_s: float | None = None
        self.queue_s = 0.0
        self.cap = num_levels  # num_levels = uncapped
        self._last_rise = clock()

    def observe_step(self, seconds: float) -> None:
        """One engine cycle's duration."""
        self.step_s = seconds if self.step_s is None else (1 - self.smoothing) * self.step_s + self.smoothing * seconds

    def observe_queue(self, seconds: float) -> None:
        """The mean wait, arrival to first step, of the rows that took their first step now."""
        self.queue_s = (1 - self.smoothing) * self.queue_s + self.smoothing * seconds

    def target(self, inflight: int, policies: int) -> int:
        """The largest cap whose predicted latency meets the objective (at least 1)."""
        if self.step_s is None or inflight == 0:
            return self.num_levels
        per_level = -(-inflight // self.max_batch_size) * max(policies, 1) * self.step_s
        budget = self.headroom * self.slo_s - self.queue_s
        return max(1, min(self.num_levels, int(budget / per_level + 1e-9)))  # 2.9999… is 3

    def update(self, inflight: int, policies: int) -> int:
        target, now = self.target(inflight, policies), self.clock()
        if target < self.cap:
            self.cap = target
            self._last_rise = now
        elif target > self.cap and now - self._last_rise >= self.rise_interval_s:
            self.cap += 1
            self._last_rise = now
        return self.cap

    @property
    def active_cap(self) -> int:
        """The cap as rows carry it: 0 when uncapped."""
        return 0 if self.cap >= self.num_levels else self.cap


class Scheduler:
    """In-flight rows per policy, and the choice of the next step's batch.

    Invariant: every row in ``_running`` has 0 < level <= top_level and is answered exactly once,
    either by ``update`` (reached level 0, or its step failed) or by ``schedule`` (deadline passed,
    cancelled). Policies take turns, one step each, so one busy policy cannot starve another.
    """

    def __init__(self, max_batch_size: int = 64, max_inflight: int = 256, governor: NfeGovernor | None = None):
        if max_batch_size < 1 or max_inflight < 1:
            raise ValueError("max_batch_size and max_inflight must be >= 1")
        self.max_batch_size = max_batch_size
        self.max_inflight = max_inflight
        self.governor = governor
        self._running: dict[str, OrderedDict[str, Row]] = {}
        self._turn: list[str] = []
        self._seq = itertools.count()

    # --- admission --------------------------------------------------------------------------------
    @property
    def inflight(self) -> int:
        return sum(len(rows) for rows in self._running.values())

    def rows(self) -> list[Row]:
        """Every admitted row not yet answered (a snapshot, for inspection and tests)."""
        return [r for rows in self._running.values() for r in rows.values()]

    def add(self, row: Row) -> None:
        """Admit a row; raises Overloaded beyond ``max_inflight`` (never queues without bound)."""
        if self.inflight >= self.max_inflight:
            raise Overloaded(f"{self.inflight} requests in flight (limit {self.max_inflight})")
        row.seq = next(self._seq)
        rows = self._running.setdefault(row.policy, OrderedDict())
        if row.key in rows:
            raise ValueError(f"request id {row.key!r} is already in flight")
        rows[row.key] = row
        if row.policy not in self._turn:
            self._turn.append(row.policy)

    def cancel(self, policy: str, key: str) -> None:
        """Mark a row cancelled; the next ``schedule`` frees it."""
        rows = self._running.get(policy)
        row = rows.get(key) if rows is not None else None
        if row is not None:
            row.cancelled = True

    def has_work(self) -> bool:
        return self.inflight > 0

    # --- the three verbs --------------------------------------------------------------------------
    def schedule(self, now: float | None = None) -> StepPlan:
        """Pick the next policy in turn and up to ``max_batch_size`` of its rows, oldest first.

        Rows past their deadline or cancelled are removed and returned as ``dropped``.
        """
        now = time.monotonic() if now is None else now
        dropped: list[Row] = []
        for rows in self._running.values():
            for rid in [rid for rid, r in rows.items() if r.cancelled or (r.deadline is not None and now > r.deadline)]:
                r = rows.pop(rid)
                r.status = Status.CANCELLED if r.cancelled else Status.EXPIRED
                r.finished_at = now
                dropped.append(r)
        for _ in range(len(self._turn)):
            policy = self._turn.pop(0)
            self._turn.append(policy)
            waiting = self._running.get(policy)
            if waiting:
                # OrderedDict keeps arrival order: the oldest rows always get a seat.
                batch = list(itertools.islice(waiting.values(), self.max_batch_size))
                if self.governor is not None:
                    self._apply_cap(batch)
                new = [r for r in batch if r.first_step is None]
                for r in new:
                    r.first_step = now
                if new and self.governor is not None:
                    self.governor.observe_queue(max(0.0, now - sum(r.arrival for r in new) / len(new)))
                return StepPlan(policy, batch, dropped, new)
        return StepPlan(None, [], dropped)

    def _apply_cap(self, batch: list[Row]) -> None:
        assert self.governor is not None
        cap = self.governor.update(self.inflight, sum(1 for rows in self._running.values() if rows))
        active = self.governor.active_cap
        for r in batch:
            if r.mode != "d3p":
                continue
            if not active or (r.max_nfe and r.max_nfe <= active):
                r.nfe_cap = 0  # uncapped, or the row's own bound is tighter
                continue
            r.nfe_cap = max(cap, r.min_nfe, r.nfe + 1)  # a chain capped midway still takes this step
            r.cap_applied = r.nfe_cap if not r.cap_applied else min(r.cap_applied, r.nfe_cap)

    def update(self, plan: StepPlan, outcome: StepOutcome, now: float | None = None) -> list[Row]:
        """Advance the planned rows to their next levels; return the rows that are finished."""
        now = time.monotonic() if now is None else now
        finished: list[Row] = []
        if plan.policy is None:
            return finished
        rows = self._running[plan.policy]
        if outcome.error is not None:
            for r in plan.rows:
                rows.pop(r.key, None)
                r.status, r.error, r.finished_at = Status.FAILED, outcome.error, now
                finished.append(r)
            return finished
        if len(outcome.next_levels) != len(plan.rows):
            raise ValueError("runner returned a different number of rows than planned")
        for r, j in zip(plan.rows, outcome.next_levels):
            start = outcome.starts.get(r.key)
            if start is not None:
                if not 0 < start <= r.level:
                    raise ValueError(f"row {r.key}: start level {start} is not in 1..{r.level}")
                r.nfe += 1  # the selection's evaluation
                r.level, r.levels = start, [start]
            if not 0 <= j < r.level:
                raise ValueError(f"row {r.key}: next level {j} does not descend from {r.level}")
            r.level = j
            r.nfe += 1
            r.levels.append(j)
            if j == 0:
                rows.pop(r.key, None)
                r.status, r.finished_at = Status.DONE, now
                finished.append(r)
        return finished
