"""The engine's scheduler with fake rows and no model (vLLM's habit: two helpers, no tensors)."""

from __future__ import annotations

import pytest

from d3p_server.scheduler import QueueFull, Row, Scheduler, Status, StepOutcome


def make_row(rid: str, policy: str = "p", top: int = 10, **kw) -> Row:
    return Row(key=rid, policy=policy, mode="fixed", steps=top, top_level=top, **kw)


def step_all(s: Scheduler, stride: int = 1, now: float = 0.0) -> tuple[list[str], list[Row]]:
    """One iteration with a fake runner that moves every row down by ``stride``."""
    plan = s.schedule(now=now)
    out = StepOutcome(next_levels=[max(r.level - stride, 0) for r in plan.rows])
    return [r.key for r in plan.rows], s.update(plan, out, now=now) + plan.dropped


def test_rows_at_different_levels_share_a_step_and_finish_independently() -> None:
    s = Scheduler(max_batch_size=8)
    s.add(make_row("a", top=2))
    s.add(make_row("b", top=5))
    ids, done = step_all(s)
    assert ids == ["a", "b"] and done == []
    ids, done = step_all(s)
    assert ids == ["a", "b"] and [r.key for r in done] == ["a"]  # a answered at once
    assert done[0].levels == [2, 1, 0] and done[0].nfe == 2 and done[0].status is Status.DONE
    s.add(make_row("c", top=5))  # joins at the next iteration, no waiting for b
    ids, _ = step_all(s)
    assert ids == ["b", "c"]


def test_batch_size_caps_rows_and_oldest_go_first() -> None:
    s = Scheduler(max_batch_size=2)
    for rid in "abc":
        s.add(make_row(rid, top=1))
    ids, done = step_all(s)
    assert ids == ["a", "b"] and [r.key for r in done] == ["a", "b"]
    ids, done = step_all(s)
    assert ids == ["c"]


def test_batch_of_one_runs_requests_one_at_a_time() -> None:
    s = Scheduler(max_batch_size=1)
    s.add(make_row("a", top=3))
    s.add(make_row("b", top=3))
    order = [step_all(s)[0][0] for _ in range(6)]
    assert order == ["a", "a", "a", "b", "b", "b"]


def test_queue_full_rejects_at_once() -> None:
    s = Scheduler(max_batch_size=4, max_inflight=2)
    s.add(make_row("a"))
    s.add(make_row("b"))
    with pytest.raises(QueueFull, match="limit 2"):
        s.add(make_row("c"))
    assert s.inflight == 2


def test_deadline_and_cancel_drop_rows_without_a_step() -> None:
    s = Scheduler()
    s.add(make_row("late", deadline=5.0))
    s.add(make_row("gone"))
    s.add(make_row("ok"))
    s.cancel("p", "gone")
    plan = s.schedule(now=6.0)
    assert [r.key for r in plan.rows] == ["ok"]
    statuses = {r.key: r.status for r in plan.dropped}
    assert statuses == {"late": Status.EXPIRED, "gone": Status.CANCELLED}
    assert s.inflight == 1


def test_policies_take_turns() -> None:
    s = Scheduler()
    s.add(make_row("a1", policy="A", top=3))
    s.add(make_row("b1", policy="B", top=3))
    plans = [s.schedule(now=0.0) for _ in range(2)]
    assert [p.policy for p in plans] == ["A", "B"]


def test_failed_step_fails_its_rows_only() -> None:
    s = Scheduler()
    s.add(make_row("a", policy="A"))
    s.add(make_row("b", policy="B"))
    plan = s.schedule()
    done = s.update(plan, StepOutcome(next_levels=[], error="boom"))
    assert [r.status for r in done] == [Status.FAILED] and done[0].error == "boom"
    assert s.inflight == 1


def test_update_refuses_a_level_that_does_not_descend() -> None:
    s = Scheduler()
    s.add(make_row("a", top=4))
    plan = s.schedule()
    with pytest.raises(ValueError, match="does not descend"):
        s.update(plan, StepOutcome(next_levels=[4]))


def test_timing_fields() -> None:
    s = Scheduler()
    s.add(make_row("a", top=1, arrival=1.0))
    plan = s.schedule(now=2.0)
    (row,) = s.update(plan, StepOutcome(next_levels=[0]), now=3.0)
    assert (row.arrival, row.first_step, row.finished_at) == (1.0, 2.0, 3.0)
