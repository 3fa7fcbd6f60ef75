"""The engine's scheduler with fake rows and no model (vLLM's habit: two helpers, no tensors)."""

from __future__ import annotations

import pytest

from d3p_server.engine.scheduler import Row, Scheduler, Status, StepOutcome
from d3p_server.wire.errors import Overloaded


def make_row(rid: str, policy: str = "p", top: int = 10, mode: str = "fixed", **kw) -> Row:
    return Row(key=rid, policy=policy, mode=mode, steps=top, top_level=top, **kw)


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
    with pytest.raises(Overloaded, match="limit 2"):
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


def test_a_falcon_start_counts_the_selection_and_restarts_the_levels() -> None:
    s = Scheduler(max_batch_size=8)
    s.add(make_row("f", mode="falcon"))
    s.add(make_row("g", mode="falcon"))  # no buffered chunk qualified: from the top, the selection still counted
    s.add(make_row("x"))
    plan = s.schedule(now=0.0)
    s.update(plan, StepOutcome(next_levels=[2, 9, 9], starts={"f": 3, "g": 10}), now=0.0)
    f, g, x = (next(r for r in plan.rows if r.key == k) for k in "fgx")
    assert (f.level, f.levels, f.nfe) == (2, [3, 2], 2) and (g.levels, g.nfe) == ([10, 9], 2) and (x.levels, x.nfe) == ([10, 9], 1)
    plan = s.schedule(now=0.0)
    done = s.update(plan, StepOutcome(next_levels=[1 if r.key == "f" else 8 for r in plan.rows]), now=0.0)
    assert done == [] and f.levels == [3, 2, 1] and f.nfe == 3
    s.add(make_row("h", mode="falcon"))
    plan = s.schedule(now=0.0)
    with pytest.raises(ValueError, match="start level 11"):
        s.update(plan, StepOutcome(next_levels=[max(r.level - 1, 0) for r in plan.rows], starts={"h": 11}), now=0.0)


def test_timing_fields() -> None:
    s = Scheduler()
    s.add(make_row("a", top=1, arrival=1.0))
    plan = s.schedule(now=2.0)
    (row,) = s.update(plan, StepOutcome(next_levels=[0]), now=3.0)
    assert (row.arrival, row.first_step, row.finished_at) == (1.0, 2.0, 3.0)


# --- load-adaptive NFE --------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _governor(clock: FakeClock, **kw):
    from d3p_server.engine.scheduler import NfeGovernor

    return NfeGovernor(slo_s=0.050, num_levels=10, max_batch_size=64, clock=clock, **kw)


def test_governor_law_predicts_latency_from_queue_depth_and_step_time() -> None:
    clock = FakeClock()
    g = _governor(clock)
    assert g.target(inflight=300, policies=1) == 10  # no step measured yet: no cap
    g.observe_step(0.005)
    # T(c) = c · ⌈R/B⌉ · P · s must stay within 0.8 · 50 ms = 40 ms.
    assert g.target(inflight=10, policies=1) == 8  # 8 · 1 · 5 ms = 40 ms
    assert g.target(inflight=200, policies=1) == 2  # ⌈200/64⌉ = 4 seats: 2 · 4 · 5 ms = 40 ms
    assert g.target(inflight=200, policies=2) == 1  # two policies take turns; never below 1
    assert g.target(inflight=0, policies=0) == 10
    g.observe_step(0.015)  # a moving average, not the last sample
    assert g.step_s == pytest.approx(0.8 * 0.005 + 0.2 * 0.015)


def test_governor_falls_at_once_and_rises_one_level_per_interval() -> None:
    clock = FakeClock()
    g = _governor(clock, rise_interval_s=0.05)
    g.observe_step(0.005)
    assert g.update(inflight=200, policies=1) == 2 and g.active_cap == 2
    caps = []
    for _ in range(12):  # the load is gone: recover one level per 50 ms, not all at once
        clock.t += 0.0501
        caps.append(g.update(inflight=0, policies=0))
    assert caps == [3, 4, 5, 6, 7, 8, 9, 10, 10, 10, 10, 10] and g.active_cap == 0
    clock.t += 0.001
    assert g.update(inflight=200, policies=1) == 2  # a burst is met within one step


def test_governor_spends_the_measured_queue_wait_before_the_steps() -> None:
    """T(c) = q + c · ⌈R/B⌉ · P · s: time already spent waiting for a first step (the frontend, the
    IPC hop, a busy core) comes out of the objective before the steps are counted."""
    from d3p_server.engine.scheduler import NfeGovernor

    clock = FakeClock()
    g = NfeGovernor(slo_s=0.050, num_levels=10, max_batch_size=4, clock=clock, smoothing=1.0)
    g.observe_step(0.005)
    assert g.target(inflight=4, policies=1) == 8  # (40 - 0) / 5
    s = Scheduler(max_batch_size=4, max_inflight=64, governor=g)
    for i in range(4):
        s.add(make_row(f"d{i}", mode="d3p", arrival=100.0 - 0.010 * (i + 1)))  # waited 10, 20, 30, 40 ms
    s.schedule(now=100.0)
    assert g.queue_s == pytest.approx(0.025)  # the mean wait of the rows that took their first step
    assert g.target(inflight=4, policies=1) == 3  # (40 - 25) / 5
    g.observe_queue(0.045)
    assert g.target(inflight=4, policies=1) == 1  # the objective is spent already: the least NFE


def test_scheduler_caps_only_d3p_rows_within_their_bounds() -> None:
    from d3p_server.engine.scheduler import NfeGovernor

    clock = FakeClock()
    g = NfeGovernor(slo_s=0.050, num_levels=10, max_batch_size=4, clock=clock)
    g.observe_step(0.005)
    s = Scheduler(max_batch_size=4, max_inflight=64, governor=g)
    rows = {
        "d": make_row("d", mode="d3p"),
        "lo": make_row("lo", mode="d3p", min_nfe=6),  # owed more than the cap: keeps its minimum
        "hi": make_row("hi", mode="d3p", max_nfe=1),  # its own bound is tighter: untouched
        "f": make_row("f"),  # fixed-10: never capped
    }
    for r in rows.values():  # the oldest four: the batch
        s.add(r)
    for i in range(12):  # 16 rows in flight: ⌈16/4⌉ = 4 seats → cap 2
        s.add(make_row(f"x{i}", mode="d3p"))
    plan = s.schedule(now=0.0)
    assert [r.key for r in plan.rows] == ["d", "lo", "hi", "f"]
    assert (rows["d"].nfe_cap, rows["d"].cap_applied) == (2, 2)
    assert rows["lo"].nfe_cap == 6 and rows["hi"].nfe_cap == 0 and rows["f"].nfe_cap == 0 and rows["f"].cap_applied == 0


def test_governor_refuses_a_nonpositive_objective() -> None:
    from d3p_server.engine.scheduler import NfeGovernor

    with pytest.raises(ValueError):
        NfeGovernor(slo_s=0, num_levels=10, max_batch_size=8)
