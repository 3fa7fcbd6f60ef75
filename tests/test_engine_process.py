"""The engine in its own process: same answers, one /metrics, deadlines,
malformed IPC frames, a load error, drain on SIGTERM and the engine killed under load."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import msgspec
import numpy as np
import pytest
import torch
from conftest import ServerThread, metric, random_obs

from d3p_client import AsyncPolicyClient, PolicyClient, RetryPolicy, Unavailable
from d3p_policy import load_checkpoint


def flat(obs: dict) -> np.ndarray:
    return np.concatenate([obs[k].ravel() for k in ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")])[None]


@pytest.fixture(scope="module")
def proc_server(tiny_checkpoint: Path):
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], max_batch_size=16)
    yield s
    s.stop()


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_served_equals_in_process(proc_server: ServerThread, tiny_checkpoint: Path, transport: str) -> None:
    policy = load_checkpoint(tiny_checkpoint)
    url = proc_server.grpc_url if transport == "grpc" else proc_server.http_url
    rng = np.random.default_rng(0)
    with PolicyClient(url) as c:
        for seed, (mode, steps, sampler) in enumerate([("d3p", 0, "d3p"), ("fixed", 10, "fixed:10"), ("fixed", 3, "fixed:3")]):
            obs = random_obs(rng)
            served = c.act(obs, mode=mode, steps=steps, seed=seed)
            local, chain = policy.sample(flat(obs), sampler, generator=torch.Generator().manual_seed(seed))
            np.testing.assert_allclose(served.actions, local[0], rtol=0, atol=1e-5)
            assert served.nfe == int(chain.nfe[0]) and list(served.levels) == chain.levels[0] and served.policy == "tiny"
            assert served.timing.total_ms >= served.timing.compute_ms >= 0


def test_concurrent_requests_are_batched_and_each_correct(proc_server: ServerThread, tiny_checkpoint: Path) -> None:
    policy = load_checkpoint(tiny_checkpoint)
    rng = np.random.default_rng(1)
    observations = [random_obs(rng) for _ in range(32)]

    async def run() -> list:
        async with AsyncPolicyClient(proc_server.grpc_url) as c:
            return await asyncio.gather(*(c.act(o, mode="fixed", steps=5, seed=i, request_id=f"r{i}") for i, o in enumerate(observations)))

    for i, r in enumerate(asyncio.run(run())):
        local, _ = policy.sample(flat(observations[i]), "fixed:5", generator=torch.Generator().manual_seed(i))
        np.testing.assert_allclose(r.actions, local[0], atol=1e-5)
        assert r.request_id == f"r{i}"
    # One /metrics covers both processes: the frontend's request counts and the engine's steps.
    assert metric(proc_server.http_url, "d3p_requests_total", transport="grpc", status="ok") >= 32
    assert metric(proc_server.http_url, "d3p_request_nfe_count", policy="tiny") >= 32
    assert metric(proc_server.http_url, "d3p_batch_rows_sum") > metric(proc_server.http_url, "d3p_batch_rows_count")
    assert_one_exposition(httpx.get(proc_server.http_url + "/metrics").text)


def assert_one_exposition(text: str) -> None:
    """Valid Prometheus text: each family's HELP and TYPE once (a scraper refuses a second one), and
    each series once, though two processes contributed families."""
    lines = text.splitlines()
    for kind in ("# HELP ", "# TYPE "):
        names = [line.split()[2] for line in lines if line.startswith(kind)]
        assert names and len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)
    series = [line.rsplit(" ", 1)[0] for line in lines if line and not line.startswith("#")]
    assert len(series) == len(set(series))


def test_deadline_and_errors_cross_the_process_boundary(proc_server: ServerThread) -> None:
    obs = {k: v.tolist() for k, v in random_obs(np.random.default_rng(2)).items()}
    r = httpx.post(proc_server.http_url + "/v1/act", json={"observation": obs, "options": {"timeout_ms": 0.001}})
    assert r.status_code == 504 and r.json()["error"]["code"] == "deadline_exceeded"
    r = httpx.post(proc_server.http_url + "/v1/act", json={"observation": {**obs, "object": [0.0] * 3}})
    assert r.status_code == 422


def test_malformed_ipc_frames_are_refused(tiny_checkpoint: Path, caplog: pytest.LogCaptureFixture) -> None:
    from d3p_server.engine.core import EngineCore
    from d3p_server.engine.process import EngineProcess
    from d3p_server.engine.runner import PolicyRunner
    from d3p_server.wire import ipc
    from d3p_server.wire.messages import EngineRequest

    class Capture:
        def __init__(self) -> None:
            self.sent: list = []

        def send(self, data) -> None:
            self.sent.append(ipc.from_engine.decode(data))

    core = EngineCore({"tiny": PolicyRunner("tiny", tiny_checkpoint)}, 8, 8)
    push = Capture()
    proc = EngineProcess(core, [push], os.getppid())  # type: ignore[list-item]
    for frame in (b"", b"\xff\xfe", msgspec.msgpack.encode({"tag": "submit"}), msgspec.msgpack.encode(["exec", "import os"])):
        proc.handle(0, frame)  # refused, logged, never raised
    assert not core.has_work() and not push.sent
    good = np.zeros(19, "<f4").tobytes()
    rows = [
        EngineRequest(key="a", policy="tiny", mode="fixed", steps=2, obs=good, seed=1, arrival=time.monotonic()),
        EngineRequest(key="b", policy="tiny", mode="fixed", steps=2, obs=good[:8], seed=1, arrival=time.monotonic()),  # wrong size
        EngineRequest(key="c", policy="nope", mode="fixed", steps=2, obs=good, seed=1, arrival=time.monotonic()),  # unknown policy
        EngineRequest(key="d", policy="tiny", mode="fixed", steps=99, obs=good, seed=1, arrival=time.monotonic()),  # impossible steps
    ]
    proc.handle(0, ipc.encode(ipc.Submit(rows, [])))
    (done,) = push.sent
    assert sorted((r.key, r.status) for r in done.rows) == [("b", "invalid_argument"), ("c", "invalid_argument"), ("d", "invalid_argument")]
    assert core.scheduler.inflight == 1  # the good row only
    assert any("malformed IPC frame" in r.getMessage() for r in caplog.records)


def test_a_load_error_in_the_engine_is_one_line(capsys, monkeypatch) -> None:
    from d3p_server.cli import main

    for k in list(os.environ):
        if k.startswith("D3P_"):
            monkeypatch.delenv(k)
    code = main(["--policy", "x=/nonexistent", "--host", "127.0.0.1", "--grpc-port", "0", "--http-port", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err and "/nonexistent" in err[-1] and "Traceback" not in "\n".join(err)
    assert err[-1].count("d3p-server:") == 1, err[-1]


def _start(tiny_checkpoint: Path, frontends: int = 1) -> tuple[subprocess.Popen, int, int, int, list[int]]:
    """The server as a user starts it; its ports, engine pid and (with several) frontend pids."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "d3p_server.cli", "--policy", f"tiny={tiny_checkpoint}", "--host", "127.0.0.1",
         "--grpc-port", "0", "--http-port", "0", "--max-batch-size", "8", "--log-level", "warning", "--frontends", str(frontends)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    line = proc.stdout.readline() if proc.stdout else ""
    assert "ready" in line, proc.stderr.read() if proc.stderr else line
    parts = line.split()  # d3p-server ready: grpc :P  http :Q  [frontends N (pids A B)  ]engine pid E
    assert parts[-3:-1] == ["engine", "pid"], line
    grpc_port, http_port, pid = int(parts[3].lstrip(":")), int(parts[5].lstrip(":")), int(parts[-1])
    assert pid not in (os.getpid(), proc.pid) and pid > 1
    frontend_pids = []
    if frontends > 1:
        assert parts[6:9] == ["frontends", str(frontends), "(pids"], line
        frontend_pids = [int(p.rstrip(")")) for p in parts[9 : 9 + frontends]]
        assert len(set(frontend_pids) | {pid, proc.pid}) == frontends + 2
    return proc, grpc_port, http_port, pid, frontend_pids


async def _load(url: str, n: int, stop_after: float) -> list:
    """``n`` concurrent robots asking back to back until ``stop_after`` seconds pass; every outcome."""
    obs = random_obs(np.random.default_rng(3))
    outcomes: list = []
    end = time.monotonic() + stop_after

    async def robot(c: AsyncPolicyClient) -> None:
        while time.monotonic() < end:
            t0 = time.monotonic()
            try:
                await c.act(obs, mode="fixed", steps=10)
                outcomes.append(("ok", time.monotonic() - t0))
            except Exception as e:
                outcomes.append((type(e).__name__, time.monotonic() - t0))
                if isinstance(e, Unavailable):
                    return

    clients = [AsyncPolicyClient(url, timeout=10, retry=RetryPolicy(attempts=1)) for _ in range(n)]
    try:
        await asyncio.gather(*(robot(c) for c in clients))
    finally:
        for c in clients:
            await c.close()
    return outcomes


@pytest.mark.slow
@pytest.mark.parametrize("frontends", [1, 2])
def test_engine_killed_under_load_fails_requests_at_once_and_exits(tiny_checkpoint: Path, frontends: int) -> None:
    proc, grpc_port, http_port, engine_pid, _ = _start(tiny_checkpoint, frontends)
    try:

        async def scenario() -> tuple[list, float]:
            load = asyncio.create_task(_load(f"grpc://127.0.0.1:{grpc_port}", 16, stop_after=20))
            await asyncio.sleep(1.0)  # under load
            killed_at = time.monotonic()
            os.kill(engine_pid, signal.SIGKILL)
            return await load, killed_at

        outcomes, killed_at = asyncio.run(scenario())
        kinds = {k for k, _ in outcomes}
        assert "ok" in kinds and kinds <= {"ok", "Unavailable"}, kinds
        # No request hangs: the load ends within a second of the kill.
        assert time.monotonic() - killed_at < 5
        unavailable = [dt for k, dt in outcomes if k == "Unavailable"]
        assert unavailable and max(unavailable) < 1.5, unavailable[:5]
        assert proc.wait(timeout=15) == 1  # the documented choice: exit non-zero, a supervisor restarts it
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow
@pytest.mark.parametrize("frontends", [1, 2])
def test_sigterm_drains_every_process_with_nothing_lost(tiny_checkpoint: Path, frontends: int) -> None:
    proc, grpc_port, http_port, engine_pid, frontend_pids = _start(tiny_checkpoint, frontends)
    try:

        async def scenario() -> list:
            obs = random_obs(np.random.default_rng(4))
            async with AsyncPolicyClient(f"grpc://127.0.0.1:{grpc_port}", timeout=20, retry=RetryPolicy(attempts=1)) as c:
                await c.info()
                calls = [asyncio.create_task(c.act(obs, mode="fixed", steps=10)) for _ in range(200)]
                await asyncio.wait(calls, return_when=asyncio.FIRST_COMPLETED)  # admitted and answering
                proc.send_signal(signal.SIGTERM)
                return await asyncio.gather(*calls, return_exceptions=True)

        results = asyncio.run(scenario())
        kinds = {type(r).__name__ for r in results}
        others = sorted({f"{type(r).__name__}: {r}" for r in results if type(r).__name__ not in ("ActResult", "Unavailable")})
        assert "ActResult" in kinds and kinds <= {"ActResult", "Unavailable"}, others  # answered, or refused while draining
        assert proc.wait(timeout=30) == 0
        for pid in [engine_pid, *frontend_pids]:
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)  # the engine and frontend processes are gone too
    finally:
        if proc.poll() is None:
            proc.kill()


def test_every_engine_status_becomes_its_error_in_the_frontend() -> None:
    from d3p_server.wire import errors
    from d3p_server.wire.messages import ChunkResult

    for status, cls in errors.BY_STATUS.items():
        field = "observation['object']" if cls is errors.InvalidArgument else ""
        answer = ChunkResult(key="k", request_id="k", policy="p", mode="d3p", status=status, message="bad", field=field)
        err = answer.error()
        assert type(err) is cls and err.status == status
        assert str(err) == ("observation['object']: bad" if field else "bad")
    ok = ChunkResult(key="k", request_id="r", policy="p", mode="d3p", actions=np.zeros((4, 7), "<f4").tobytes(), shape=(4, 7), nfe=3)
    assert ok.error() is None and ok.chunk.shape == (4, 7)
    failed = ChunkResult.failed(ok_request(), errors.InvalidArgument("observation['x']", "no"))
    assert failed.error().field == "observation['x']" and str(failed.error()) == "observation['x']: no"  # type: ignore[union-attr]


def ok_request():
    from d3p_server.wire.messages import EngineRequest

    return EngineRequest(key="k", policy="p", obs=b"", mode="d3p", steps=10, request_id="r")


def test_admission_screens_a_batch_of_arrivals_row_by_row(tiny_checkpoint: Path) -> None:
    """The engine screens arrivals in one pass per policy; only the offending rows are refused,
    each with an error naming its field, and the rest are admitted."""
    from d3p_server.engine.core import EngineCore
    from d3p_server.engine.runner import PolicyRunner
    from d3p_server.wire.errors import InvalidArgument, Overloaded
    from d3p_server.wire.messages import EngineRequest

    core = EngineCore({"tiny": PolicyRunner("tiny", tiny_checkpoint)}, 8, 3)
    good = flat(random_obs(np.random.default_rng(4)))[0].astype("<f4")
    nan, huge = good.copy(), good.copy()
    nan[1] = np.nan
    huge[12] = 3.0e38  # robot0_eef_pos element 2 (object is the first 10 values)

    def req(key: str, obs: np.ndarray, policy: str = "tiny") -> EngineRequest:
        return EngineRequest(key=key, policy=policy, obs=obs.tobytes(), mode="fixed", steps=2, arrival=time.monotonic())

    arrivals = [req("a", good), req("b", nan), req("c", huge), req("d", good[:5]), req("e", good)]
    refused = {r.key: r.error() for r in core.admit(arrivals)}
    assert sorted(refused) == ["b", "c", "d"]
    assert all(isinstance(e, InvalidArgument) for e in refused.values())
    assert str(refused["b"]) == "observation['object']: contains NaN or Inf"
    assert str(refused["c"]).startswith("observation['robot0_eef_pos']: element 2 = 3e+38 is outside the range")
    assert "do not fit tiny" in str(refused["d"])
    assert core.scheduler.inflight == 2
    more = {r.key: r.error() for r in core.admit([req("f", good), req("g", good)])}  # the limit is 3
    assert list(more) == ["g"] and isinstance(more["g"], Overloaded)


def test_float32_and_float64_requests_give_the_same_chunk(proc_server: ServerThread) -> None:
    """Float32 tensors of the spec's shapes take the fast path (bytes joined, screened by the
    engine); float64 ones are decoded and checked in the frontend. Same seed, same chunk."""
    import grpc

    from d3p.v1 import codec
    from d3p.v1 import policy_pb2 as pb
    from d3p.v1 import policy_pb2_grpc as pb_grpc

    obs = random_obs(np.random.default_rng(9))
    opts = pb.ActOptions(mode=pb.MODE_FIXED, steps=5, seed=11)
    with grpc.insecure_channel(f"127.0.0.1:{proc_server.server.grpc_port}") as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        a32, a64 = (
            codec.decode(stub.Act(pb.ActRequest(observation=[codec.encode(k, v.astype(dt)) for k, v in obs.items()], options=opts)).actions)
            for dt in (np.float32, np.float64)
        )
        shuffled = pb.ActRequest(observation=[codec.encode(k, obs[k]) for k in reversed(list(obs))], options=opts)  # any key order
        a_rev = codec.decode(stub.Act(shuffled).actions)
    np.testing.assert_array_equal(a32, a64)
    np.testing.assert_array_equal(a32, a_rev)


class _Capture:
    """An engine-side socket that keeps what the engine sends."""

    def __init__(self) -> None:
        self.sent: list = []

    def send(self, data) -> None:
        from d3p_server.wire import ipc

        self.sent.append(ipc.from_engine.decode(data))

    def fileno(self) -> int:
        return 99

    def close(self) -> None:
        pass


def test_the_engine_answers_each_frontend_on_its_own_socket(tiny_checkpoint: Path, caplog: pytest.LogCaptureFixture) -> None:
    from d3p_server.engine.core import EngineCore
    from d3p_server.engine.process import EngineProcess
    from d3p_server.engine.runner import PolicyRunner
    from d3p_server.wire import ipc
    from d3p_server.wire.messages import EngineRequest

    core = EngineCore({"tiny": PolicyRunner("tiny", tiny_checkpoint)}, 8, 16)
    a, b = _Capture(), _Capture()
    proc = EngineProcess(core, [a, b], os.getppid())  # type: ignore[list-item]
    good = np.zeros(19, "<f4").tobytes()

    def row(key: str) -> EngineRequest:
        return EngineRequest(key=key, policy="tiny", obs=good, mode="fixed", steps=3, seed=1, request_id=key, arrival=time.monotonic())

    proc.handle(0, ipc.encode(ipc.Submit([row("0.1"), row("0.2"), row("0.3")], [])))
    proc.handle(1, ipc.encode(ipc.Submit([row("1.1"), row("0.1")], [("tiny", "0.2")])))  # a clash; another's row to cancel
    (refused,) = b.sent
    assert [(r.key, r.status) for r in refused.rows] == [("0.1", "invalid_argument")] and "already in flight" in refused.rows[0].message
    assert core.scheduler.inflight == 4 and any("already in flight" in r.getMessage() for r in caplog.records)
    proc.handle(0, ipc.encode(ipc.Submit([], [("tiny", "0.3")])))  # its own: cancelled
    b.sent.clear()
    while core.has_work():
        plan = core.schedule()
        assert proc._answer(core.update(plan, core.execute(plan)))
    got_a = {r.key: r.status for d in a.sent for r in d.rows}
    got_b = {r.key: r.status for d in b.sent for r in d.rows}
    assert got_a == {"0.1": "ok", "0.2": "ok", "0.3": "cancelled"} and got_b == {"1.1": "ok"}
    assert not proc.owner and not proc.stopping
    proc.handle(0, ipc.encode(ipc.Submit([row("0.4")], [])))
    proc._closed(0)  # frontend 0 went away with a row in flight: cancelled, and no answer is owed to it
    assert proc.open == {1} and not proc.stopping
    plan = core.schedule()
    assert proc._answer(core.update(plan, core.execute(plan))) and not core.has_work() and not proc.owner
    proc.handle(1, ipc.encode(ipc.Stop()))
    assert proc.stopping  # every frontend has stopped or closed: the run loop returns


@pytest.mark.slow
def test_frontends_share_both_ports_and_one_metrics(tiny_checkpoint: Path) -> None:
    """Two frontend processes on the same ports: fresh connections land on either, and every
    /metrics answer, whichever frontend gives it, counts all of their requests once."""
    proc, grpc_port, http_port, engine_pid, frontend_pids = _start(tiny_checkpoint, frontends=2)
    try:
        obs = random_obs(np.random.default_rng(5))
        for _ in range(12):  # a new connection each time
            with PolicyClient(f"grpc://127.0.0.1:{grpc_port}") as c:
                c.act(obs, mode="fixed", steps=2)
            with PolicyClient(f"http://127.0.0.1:{http_port}") as c:
                c.act(obs, mode="fixed", steps=2)
        url = f"http://127.0.0.1:{http_port}"
        for _ in range(6):
            text = httpx.get(url + "/metrics", headers={"Connection": "close"}).text
            assert_one_exposition(text)
            assert metric(url, "d3p_requests_total", transport="grpc", status="ok") == 12
            assert metric(url, "d3p_requests_total", transport="http", status="ok") == 12
            assert metric(url, "d3p_request_nfe_count", policy="tiny") == 24
        os.kill(frontend_pids[1], signal.SIGKILL)  # one frontend dies: the whole server stops, non-zero
        assert proc.wait(timeout=30) == 1
        for pid in (engine_pid, frontend_pids[0]):  # the others drained and exited
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_failing_engine_thread_fails_its_requests_like_a_dead_engine_process(tiny_checkpoint: Path, monkeypatch) -> None:
    """The in-process engine's counterpart of a dead engine process: a bug in a step fails every
    request in flight with UNAVAILABLE, turns the client unavailable and calls ``on_death``."""
    from d3p_server.engine.core import EngineCore
    from d3p_server.engine.inprocess import InProcessEngine
    from d3p_server.wire.errors import Unavailable as EngineUnavailable
    from d3p_server.wire.messages import EngineConfig, EngineRequest

    def broken(self, plan):
        raise RuntimeError("a bug in the step")

    monkeypatch.setattr(EngineCore, "execute", broken)
    deaths: list[int] = []

    async def scenario() -> None:
        engine = InProcessEngine(EngineConfig(policies={"tiny": str(tiny_checkpoint)}), on_death=deaths.append)
        await engine.start()
        obs = np.zeros(19, "<f4").tobytes()
        futures = [engine.submit(EngineRequest(policy="tiny", mode="fixed", steps=2, obs=obs, seed=i))[1] for i in range(3)]
        for fut in futures:
            with pytest.raises(EngineUnavailable, match="RuntimeError: a bug in the step"):
                await asyncio.wait_for(fut, 30)
        assert not engine.alive and engine.full()
        with pytest.raises(EngineUnavailable):
            engine.submit(EngineRequest(policy="tiny", mode="fixed", steps=2, obs=obs))
        await engine.aclose()

    asyncio.run(scenario())
    assert deaths == [1]
