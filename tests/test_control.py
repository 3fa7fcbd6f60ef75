"""The fixed-rate control loop with a fake robot and client, and the robosuite driver for real."""

from __future__ import annotations

import heapq
from concurrent.futures import Future

import numpy as np
import pytest
from conftest import ServerThread

from d3p_client import ActResult, PolicyClient, Timing
from d3p_client.control import ControlConfig, ControlLoop, run_episodes


class FakeRobot:
    def __init__(self) -> None:
        self.applied: list[np.ndarray] = []
        self.observed = 0

    def observe(self) -> dict[str, np.ndarray]:
        self.observed += 1
        return {"x": np.array([float(len(self.applied))], np.float32)}

    def apply(self, action: np.ndarray) -> None:
        self.applied.append(np.asarray(action))


class FakeClient:
    """Answers with a chunk whose rows are (chunk index, row) markers; its round trip of
    ``latency_s`` passes on the ``SimClock`` (virtual time), not on the wall clock."""

    def __init__(self, latency_s: float, act_steps: int = 4):
        self.latency_s = latency_s
        self.act_steps = act_steps
        self.calls = 0

    def act(self, obs, **options) -> ActResult:
        k = self.calls
        self.calls += 1
        actions = np.array([[k, r, 0.0, 0.0, 0.0, 0.0, 1.0] for r in range(self.act_steps + 2)], np.float32)
        return ActResult(actions, 3, (10, 5, 2, 0), Timing(0, 0, 0), self.latency_s * 1e3, "p", "d3p", self.act_steps, "", str(k))


class SimClock:
    """Virtual time for ``ControlLoop``, and its executor: ``sleep`` and ``wait`` advance time; a
    submitted call's future completes ``result.latency_ms`` after it was submitted. Everything
    runs on the test's thread, so timing assertions are exact and independent of machine load."""

    def __init__(self) -> None:
        self.now = 0.0
        self._due: list[tuple[float, int, Future, ActResult]] = []
        self._n = 0

    def monotonic(self) -> float:
        return self.now

    def _advance(self, until: float) -> None:
        while self._due and self._due[0][0] <= until:
            due, _, fut, result = heapq.heappop(self._due)
            self.now = max(self.now, due)
            fut.set_result(result)
        self.now = max(self.now, until)

    def sleep(self, seconds: float) -> None:
        self._advance(self.now + seconds)

    def wait(self, future: Future) -> ActResult:
        if not future.done():
            due = next(d for d, _, f, _ in self._due if f is future)
            self._advance(due)
        return future.result()

    def submit(self, fn, /, *args, **kwargs) -> Future:
        result = fn(*args, **kwargs)
        fut: Future = Future()
        self._n += 1
        heapq.heappush(self._due, (self.now + result.latency_ms / 1e3, self._n, fut, result))
        return fut

    def shutdown(self, wait: bool = True) -> None:
        pass


def _loop(latency_s: float, config: ControlConfig, robot: FakeRobot) -> ControlLoop:
    clock = SimClock()
    return ControlLoop(FakeClient(latency_s), robot, config, clock=clock, executor=clock)


def test_executes_ta_rows_of_each_chunk_in_order() -> None:
    robot = FakeRobot()
    loop = _loop(0.0, ControlConfig(rate_hz=None, prefetch_steps=0), robot)
    stats = loop.run(10)
    loop.close()
    markers = [(int(a[0]), int(a[1])) for a in robot.applied]
    assert markers == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2), (1, 3), (2, 0), (2, 1)]
    assert stats.chunks == 3 and stats.nfe == [3, 3, 3]


def test_prefetch_hides_latency_shorter_than_the_lead() -> None:
    # 20 ms round trip, 100 Hz (10 ms ticks), prefetch 3 ticks ahead: the next chunk is always there.
    robot = FakeRobot()
    loop = _loop(0.02, ControlConfig(rate_hz=100, prefetch_steps=3), robot)
    stats = loop.run(16)
    loop.close()
    # The one overrun is the first tick, which waits for the first chunk (no chunk to prefetch from).
    assert stats.late_ticks == 0 and stats.steps == 16 and stats.overruns == 1


def test_prefetch_shorter_than_the_latency_is_late() -> None:
    # 35 ms round trip, 10 ms ticks, requested 1 tick ahead: each chunk after the first is late.
    robot = FakeRobot()
    loop = _loop(0.035, ControlConfig(rate_hz=100, prefetch_steps=1), robot)
    stats = loop.run(12)
    loop.close()
    assert stats.late_ticks == 2 and stats.chunks == 3


def test_late_chunk_hold_applies_the_hold_action() -> None:
    robot = FakeRobot()
    hold = np.zeros(7, np.float32)
    hold[6] = -5.0  # recognisable
    loop = _loop(0.05, ControlConfig(rate_hz=200, prefetch_steps=0, on_late="hold", hold_action=hold), robot)
    stats = loop.run(12)
    loop.close()
    held = [a for a in robot.applied if a[6] == -5.0]
    # 50 ms round trip at 5 ms ticks, requested as a chunk's last row is applied: the 8 ticks left
    # of the 12 are all held (the next chunk would arrive on the 10th).
    assert stats.late_ticks == len(held) == 8
    assert len(robot.applied) == 12


def test_late_chunk_repeat_reapplies_the_last_action() -> None:
    robot = FakeRobot()
    loop = _loop(0.05, ControlConfig(rate_hz=200, prefetch_steps=0, on_late="repeat"), robot)
    stats = loop.run(12)
    loop.close()
    repeats = [i for i in range(1, len(robot.applied)) if np.array_equal(robot.applied[i], robot.applied[i - 1])]
    assert stats.late_ticks == len(repeats) == 8


def test_late_chunk_wait_counts_late_ticks_and_applies_only_policy_actions() -> None:
    robot = FakeRobot()
    loop = _loop(0.03, ControlConfig(rate_hz=200, prefetch_steps=0, on_late="wait"), robot)
    stats = loop.run(8)
    loop.close()
    assert stats.late_ticks == 1  # the second chunk (the first is not late by definition)
    assert [int(a[1]) for a in robot.applied] == [0, 1, 2, 3, 0, 1, 2, 3]


def test_real_clock_loop_runs_with_a_thread_pool() -> None:
    """The default clock and executor (no timing asserted: a shared machine's wall clock is noisy)."""
    robot = FakeRobot()
    loop = ControlLoop(FakeClient(0.0), robot, ControlConfig(rate_hz=1000, prefetch_steps=1))
    stats = loop.run(9)
    loop.close()
    assert stats.steps == 9 and stats.chunks == 3 and [int(a[1]) for a in robot.applied[:4]] == [0, 1, 2, 3]


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="on_late"):
        ControlLoop(FakeClient(0), FakeRobot(), ControlConfig(on_late="crash"))  # type: ignore[arg-type]


@pytest.mark.slow
def test_robosuite_driver_runs_a_short_episode_through_the_server(server: ServerThread) -> None:
    with PolicyClient(server.grpc_url) as client:
        episodes = run_episodes(
            client, "lift", 1, config=ControlConfig(rate_hz=None, prefetch_steps=0, act_options={"mode": "fixed", "steps": 2}), horizon=12
        )
    (ep,) = episodes
    assert ep["steps"] == 12 and ep["chunks"] == 3 and ep["nfe_mean"] == 2
    assert ep["latency_ms_p50"] > 0 and set(ep) >= {"success", "return", "first_success_step"}


def test_loadtest_closed_and_open_loop_run_and_report(server: ServerThread, tmp_path) -> None:
    import json

    from d3p_loadtest.run import main as loadtest

    out = tmp_path / "closed.json"
    assert (
        loadtest(
            [
                "closed",
                "--url",
                server.grpc_url,
                "--clients",
                "4",
                "--call-hz",
                "0",
                "--duration",
                "1",
                "--mode",
                "fixed",
                "--steps",
                "3",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    r = json.loads(out.read_text())
    assert r["answered"] > 4 and r["errors"] == 0 and r["nfe_mean"] == 3 and r["latency_ms_p99"] >= r["latency_ms_p50"] > 0
    out = tmp_path / "open.json"
    assert loadtest(["open", "--url", server.http_url, "--rate", "50", "--duration", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["sent"] > 10 and r["answered"] + r["rejected"] + r["deadline_exceeded"] == r["sent"]
