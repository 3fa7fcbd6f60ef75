"""The server over real loopback sockets: both transports, the client SDK, errors and operations."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import torch
from conftest import ServerThread, metric, random_obs, self_signed_cert, wait_for
from grpc_health.v1 import health_pb2, health_pb2_grpc
from prometheus_client.parser import text_string_to_metric_families

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb
from d3p.v1 import policy_pb2_grpc as pb_grpc
from d3p_client import (
    ActOptions,
    AsyncPolicyClient,
    DeadlineExceeded,
    InvalidInput,
    Overloaded,
    PolicyClient,
    PolicyNotFound,
    RetryPolicy,
    Unauthenticated,
    Unavailable,
)
from d3p_policy import load_checkpoint


def flat(obs: dict) -> np.ndarray:
    return np.concatenate([obs[k].ravel() for k in ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")])[None]


@pytest.mark.parametrize("transport", ["grpc", "http"])
@pytest.mark.parametrize(("mode", "steps", "sampler"), [("fixed", 10, "fixed:10"), ("fixed", 3, "fixed:3"), ("d3p", 0, "d3p")])
def test_served_equals_in_process(server: ServerThread, tiny_checkpoint: Path, transport: str, mode: str, steps: int, sampler: str) -> None:
    policy = load_checkpoint(tiny_checkpoint)
    url = server.grpc_url if transport == "grpc" else server.http_url
    rng = np.random.default_rng(0)
    with PolicyClient(url) as client:
        for seed in range(3):
            obs = random_obs(rng)
            served = client.act(obs, mode=mode, steps=steps, seed=seed)
            local, chain = policy.sample(flat(obs), sampler, generator=torch.Generator().manual_seed(seed))
            np.testing.assert_allclose(served.actions, local[0], rtol=0, atol=1e-5)
            assert served.nfe == int(chain.nfe[0]) and list(served.levels) == chain.levels[0]
            assert served.mode == mode and served.policy == "tiny" and served.act_steps == 4
            assert served.timing.total_ms >= served.timing.compute_ms >= 0
            assert served.latency_ms > 0


def test_concurrent_requests_are_batched_and_each_correct(server: ServerThread, tiny_checkpoint: Path) -> None:
    policy = load_checkpoint(tiny_checkpoint)
    rng = np.random.default_rng(1)
    observations = [random_obs(rng) for _ in range(24)]
    modes = [("d3p", 0, "d3p"), ("fixed", 10, "fixed:10"), ("fixed", 2, "fixed:2")]

    async def run() -> list:
        clients = [AsyncPolicyClient(server.grpc_url), AsyncPolicyClient(server.http_url)]
        try:
            calls = [
                clients[i % 2].act(o, mode=modes[i % 3][0], steps=modes[i % 3][1], seed=i, request_id=f"r{i}")
                for i, o in enumerate(observations)
            ]
            return await asyncio.gather(*calls)
        finally:
            for c in clients:
                await c.close()

    results = asyncio.run(run())
    for i, (o, r) in enumerate(zip(observations, results)):
        local, chain = policy.sample(flat(o), modes[i % 3][2], generator=torch.Generator().manual_seed(i))
        np.testing.assert_allclose(r.actions, local[0], atol=1e-5)
        assert r.request_id == f"r{i}" and r.nfe == int(chain.nfe[0])
    text = httpx.get(server.http_url + "/metrics").text
    batch = {s.name: s.value for f in text_string_to_metric_families(text) if f.name == "d3p_batch_rows" for s in f.samples}
    assert batch["d3p_batch_rows_sum"] > batch["d3p_batch_rows_count"]  # some steps held several rows


def test_info_and_list(server: ServerThread) -> None:
    for url in (server.grpc_url, server.http_url):
        with PolicyClient(url) as c:
            info = c.info()
            assert info.name == "tiny" and info.is_default and info.has_adaptor and not info.adaptor_trained
            assert [s.name for s in info.observation] == ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
            assert info.action.shape == (4, 7) and info.num_levels == 10
            assert [p.name for p in c.list_policies()] == ["tiny"]
            with pytest.raises(PolicyNotFound):
                c.info("nope")


def _raw_grpc_act(server: ServerThread, tensors: list, **opts):
    with grpc.insecure_channel(f"127.0.0.1:{server.server.grpc_port}") as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        return stub.Act(pb.ActRequest(observation=tensors, options=pb.ActOptions(**opts)), timeout=5)


def _good_tensors(rng) -> list:
    return [codec.encode(k, v) for k, v in random_obs(rng).items()]


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda t: t[:3], "observation['robot0_gripper_qpos']"),  # missing key
        (lambda t: [*t, codec.encode("joint_pos", np.zeros(7))], "observation['joint_pos']"),  # unknown key
        (lambda t: [codec.encode("object", np.zeros(9)), *t[1:]], "observation['object']"),  # shape
        (
            lambda t: [pb.Tensor(name="object", shape=[10], dtype=pb.DTYPE_UNSPECIFIED, data=b"\0" * 40), *t[1:]],
            "observation['object']",
        ),  # dtype
        (
            lambda t: [pb.Tensor(name="object", shape=[10], dtype=pb.DTYPE_FLOAT32, data=b"\0" * 39), *t[1:]],
            "observation['object']",
        ),  # bytes
        (lambda t: [codec.encode("object", np.full(10, np.nan, np.float32)), *t[1:]], "observation['object']"),  # NaN
        (lambda t: [codec.encode("object", np.full(10, np.inf, np.float32)), *t[1:]], "observation['object']"),  # Inf
        (lambda t: [*t, codec.encode("object", np.zeros(10))], "observation['object']"),  # given twice
    ],
)
def test_grpc_validation_errors_name_the_field(server: ServerThread, mutate, field: str) -> None:
    rng = np.random.default_rng(2)
    with pytest.raises(grpc.RpcError) as e:
        _raw_grpc_act(server, mutate(_good_tensors(rng)))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert field in e.value.details()
    # Other requests are unaffected.
    assert _raw_grpc_act(server, _good_tensors(rng)).nfe > 0


@pytest.mark.parametrize(
    ("opts", "field"),
    [
        ({"mode": pb.MODE_FIXED, "steps": 11}, "options.steps"),
        ({"max_nfe": 11}, "options.max_nfe"),
        ({"min_nfe": 5, "max_nfe": 3}, "options.min_nfe"),
        ({"mode": 7}, "options.mode"),
    ],
)
def test_grpc_option_errors(server: ServerThread, opts: dict, field: str) -> None:
    with pytest.raises(grpc.RpcError) as e:
        _raw_grpc_act(server, _good_tensors(np.random.default_rng(3)), **opts)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and field in e.value.details()


def test_oversize_request_is_invalid_argument(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], max_request_bytes=2048)
    try:
        big = [codec.encode("object", np.zeros(1000, np.float32))]
        with pytest.raises(grpc.RpcError) as e:
            _raw_grpc_act(s, big)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "exceeds the limit" in e.value.details()
        r = httpx.post(s.http_url + "/v1/act", content=b"x" * 5000, headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["error"]["field"] == "request"
    finally:
        s.stop()


def test_http_json_errors(server: ServerThread) -> None:
    obs = {k: v.tolist() for k, v in random_obs(np.random.default_rng(4)).items()}
    ok = httpx.post(server.http_url + "/v1/act", json={"observation": obs, "options": {"mode": "fixed", "steps": 2}})
    assert ok.status_code == 200 and ok.json()["nfe"] == 2
    bad = httpx.post(server.http_url + "/v1/act", json={"observation": {**obs, "object": [0.0] * 9}})
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "observation['object']"
    bad = httpx.post(server.http_url + "/v1/act", json={"observation": obs, "options": {"mode": "slow"}})
    assert bad.status_code == 422 and "options.mode" in bad.json()["error"]["field"]
    bad = httpx.post(server.http_url + "/v1/act", content=b"{not json", headers={"content-type": "application/json"})
    assert bad.status_code == 422
    bad = httpx.post(server.http_url + "/v1/act", content=b"\xff\x00garbage", headers={"content-type": "application/x-protobuf"})
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "request"
    missing = httpx.post(server.http_url + "/v1/act", json={"observation": obs, "options": {"policy": "nope"}})
    assert missing.status_code == 404
    assert httpx.get(server.http_url + "/openapi.json").json()["paths"]["/v1/act"]


def test_client_checks_inputs_before_sending(server: ServerThread) -> None:
    obs = random_obs(np.random.default_rng(5))
    with PolicyClient(server.grpc_url) as c:
        with pytest.raises(InvalidInput) as e:
            c.act({**obs, "object": np.zeros(3)})
        assert e.value.field == "observation['object']"
        with pytest.raises(InvalidInput):
            c.act({k: v for k, v in obs.items() if k != "object"})


def test_queue_full_is_rejected_at_once(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], max_inflight=2)
    obs = random_obs(np.random.default_rng(6))
    try:
        s.server.engine.pause()

        async def run():
            async with AsyncPolicyClient(s.grpc_url, timeout=10) as c:
                first = [asyncio.create_task(c.act(obs, seed=i)) for i in range(2)]
                while s.server.engine.inflight < 2:
                    await asyncio.sleep(0.01)
                with pytest.raises(Overloaded) as e:
                    await c.act(obs)
                assert e.value.retry_after_s is not None
                r = httpx.post(s.http_url + "/v1/act", json={"observation": {k: v.tolist() for k, v in obs.items()}})
                assert r.status_code == 429 and "retry-after" in r.headers
                s.server.engine.resume()
                return await asyncio.gather(*first)

        done = asyncio.run(run())
        assert all(r.nfe > 0 for r in done)
    finally:
        s.stop()


def test_deadline_and_cancel_free_their_rows(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"])
    obs = random_obs(np.random.default_rng(7))
    try:
        s.server.engine.pause()
        with PolicyClient(s.grpc_url) as c:
            with pytest.raises(DeadlineExceeded):
                c.act(obs, timeout=0.2)
        answers: list = []
        body = {"observation": {k: v.tolist() for k, v in obs.items()}, "options": {"timeout_ms": 200}}
        th = threading.Thread(target=lambda: answers.append(httpx.post(s.http_url + "/v1/act", json=body, timeout=5)))
        th.start()
        wait_for(lambda: s.inspect().rows == 2, what="both requests admitted by the engine")
        # Both rows' deadlines (200 ms from arrival) pass while the engine holds them; it drops
        # them on its next step.
        time.sleep(0.3)
        s.server.engine.resume()
        th.join(timeout=5)
        r = answers[0]
        wait_for(lambda: s.server.engine.inflight == 0, what="the expired rows to be freed")
        assert r.status_code == 504  # answered once the engine dropped the row
        assert metric(s.http_url, "d3p_requests_total", status="deadline_exceeded") >= 1

        # A call cancelled by its client frees its row too.
        s.server.engine.pause()
        with grpc.insecure_channel(f"127.0.0.1:{s.server.grpc_port}") as ch:
            fut = pb_grpc.PolicyServiceStub(ch).Act.future(
                pb.ActRequest(observation=[codec.encode(k, v) for k, v in obs.items()]), timeout=10
            )
            wait_for(lambda: s.server.engine.inflight == 1, what="the call admitted")
            fut.cancel()
            wait_for(lambda: metric(s.http_url, "d3p_requests_total", status="cancelled") >= 1, what="the server to see the cancel")
        s.server.engine.resume()
        wait_for(lambda: s.server.engine.inflight == 0, what="the cancelled row to be freed")
        state = s.inspect()
        assert state.rows == 0 and state.row_states == {"tiny": 0}  # dropped rows leave no state behind
    finally:
        s.stop()


def test_streaming_session(server: ServerThread) -> None:
    rng = np.random.default_rng(8)
    with PolicyClient(server.grpc_url) as c, c.stream() as session:
        results = [session.act(random_obs(rng), mode="fixed", steps=k, seed=k) for k in (1, 5, 10)]
    assert [r.nfe for r in results] == [1, 5, 10]
    with PolicyClient(server.grpc_url) as c, c.stream() as session, pytest.raises(TypeError):
        session.act(random_obs(rng), stpes=3)  # type: ignore[call-arg]  # a typo is an error, not a silent default


def test_a_failed_stream_message_does_not_end_the_stream(server: ServerThread) -> None:
    """StreamAct answers a message it cannot serve with its error and keeps the stream open."""
    rng = np.random.default_rng(18)
    bad = {**random_obs(rng), "object": np.full(10, 1e9, np.float32)}  # outside the policy's range
    with PolicyClient(server.grpc_url, check_inputs=False) as c, c.stream() as session:
        with pytest.raises(InvalidInput, match=r"observation\['object'\]: element 0") as e:
            session.act(bad, request_id="bad-1")
        assert e.value.field == "observation['object']"
        with pytest.raises(PolicyNotFound, match="no policy named 'nope'"):
            session.act(random_obs(rng), policy="nope")
        assert session.act(random_obs(rng), mode="fixed", steps=2).nfe == 2  # the same stream goes on

    async def run_async() -> int:
        async with AsyncPolicyClient(server.grpc_url, check_inputs=False) as c:
            async with c.stream() as session:
                with pytest.raises(InvalidInput):
                    await session.act(bad)
                return (await session.act(random_obs(rng), mode="fixed", steps=3)).nfe

    assert asyncio.run(run_async()) == 3


def test_async_client_has_the_sync_clients_calls(server: ServerThread) -> None:
    """One core under both clients: list_policies, stream, and the float32 conversion with
    check_inputs=False, with the same answers as the blocking client."""
    rng = np.random.default_rng(21)
    obs = random_obs(rng)
    as64 = {k: v.astype(np.float64) for k, v in obs.items()}
    with PolicyClient(server.grpc_url) as c, c.stream() as session:
        want = [session.act(obs, mode="fixed", steps=k, seed=k).actions for k in (2, 4)]
        names = [p.name for p in c.list_policies()]

    async def run() -> tuple[list, list, list]:
        streamed, listed, unchecked = [], [], []
        for url in (server.grpc_url, server.http_url):
            async with AsyncPolicyClient(url) as c, c.stream() as session:
                streamed.append([(await session.act(obs, mode="fixed", steps=k, seed=k)).actions for k in (2, 4)])
                listed.append([p.name for p in await c.list_policies()])
                with pytest.raises(TypeError):
                    await session.act(obs, stpes=3)  # type: ignore[call-arg]
            async with AsyncPolicyClient(url, check_inputs=False) as c:
                req = await c._prepare(as64, ActOptions(mode="fixed", steps=2, seed=2))
                assert {t.dtype for t in req.observation} == {pb.DTYPE_FLOAT32}  # converted, though not checked
                unchecked.append((await c.act(as64, mode="fixed", steps=2, seed=2)).actions)
        return streamed, listed, unchecked

    streamed, listed, unchecked = asyncio.run(run())
    for got in streamed:
        for a, b in zip(got, want):
            np.testing.assert_allclose(a, b, atol=1e-6)
    assert listed == [names, names] and names == ["tiny"]
    for a in unchecked:  # float64 in, converted to float32 by the client: the same chunk
        np.testing.assert_allclose(a, want[0], atol=1e-6)


def test_metrics_exposed_and_parseable(server: ServerThread) -> None:
    with PolicyClient(server.http_url) as c:
        c.act(random_obs(np.random.default_rng(9)), mode="fixed", steps=4)
    families = {f.name for f in text_string_to_metric_families(httpx.get(server.http_url + "/metrics").text)}
    for name in (
        "d3p_request_latency_seconds",
        "d3p_request_nfe",
        "d3p_queue_time_seconds",
        "d3p_batch_rows",
        "d3p_engine_step_seconds",
        "d3p_inflight_requests",
        "d3p_requests",
    ):
        assert name in families, name
    assert metric(server.http_url, "d3p_request_nfe_count", policy="tiny", mode="fixed") >= 1


def test_health_and_readiness(server: ServerThread) -> None:
    assert httpx.get(server.http_url + "/healthz").status_code == 200
    assert httpx.get(server.http_url + "/readyz").status_code == 200
    with grpc.insecure_channel(f"127.0.0.1:{server.server.grpc_port}") as ch:
        resp = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service="d3p.v1.PolicyService"), timeout=5)
        assert resp.status == health_pb2.HealthCheckResponse.SERVING


def test_token_is_required_on_both_transports(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], token="s3cret")
    obs = random_obs(np.random.default_rng(10))
    try:
        for url in (s.grpc_url, s.http_url):
            for token in (None, "wrong"):
                with PolicyClient(url, token=token) as c, pytest.raises(Unauthenticated):
                    c.info()
            with PolicyClient(url, token="s3cret") as c:
                assert c.act(obs).nfe > 0
        assert httpx.get(s.http_url + "/healthz").status_code == 200  # probes stay open
    finally:
        s.stop()


def test_tls_round_trip(tiny_checkpoint: Path, tmp_path: Path) -> None:
    key, cert = self_signed_cert(tmp_path)
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], tls_cert=cert, tls_key=key)
    obs = random_obs(np.random.default_rng(11))
    try:
        for url in (f"grpcs://localhost:{s.server.grpc_port}", f"https://localhost:{s.server.http_port}"):
            with PolicyClient(url, root_certificates=cert.read_bytes()) as c:
                assert c.act(obs, mode="fixed", steps=2).nfe == 2
        with PolicyClient(f"https://localhost:{s.server.http_port}", retry=RetryPolicy(attempts=1)) as c, pytest.raises(Unavailable):
            c.info()  # an untrusted certificate is refused

        async def run_async() -> list[int]:
            nfes = []
            # tls=True upgrades a plain scheme, on both transports, in the async client as in the sync one
            for url in (f"grpc://localhost:{s.server.grpc_port}", f"http://localhost:{s.server.http_port}"):
                async with AsyncPolicyClient(url, tls=True, root_certificates=cert.read_bytes()) as c:
                    nfes.append((await c.act(obs, mode="fixed", steps=3)).nfe)
            return nfes

        assert asyncio.run(run_async()) == [3, 3]
    finally:
        s.stop()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_client_retries_until_a_late_server_is_up(tiny_checkpoint: Path) -> None:
    http_port = _free_port()
    holder: dict = {}
    # A bare socket holds the port: the server starts only once the client's first attempt has
    # reached it and been turned away, so the client must retry to succeed.
    gate = socket.socket()
    gate.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    gate.bind(("127.0.0.1", 0))
    gate.listen()
    port = gate.getsockname()[1]

    def start_on_port() -> None:
        conn, _ = gate.accept()
        conn.close()
        gate.close()
        holder["s"] = ServerThread(policies=[f"tiny={tiny_checkpoint}"], grpc_port=port, http_port=http_port)

    t = threading.Thread(target=start_on_port)
    t.start()
    try:
        # The timeout covers every try and wait: long enough for the server to load and warm up.
        with PolicyClient(f"grpc://127.0.0.1:{port}", timeout=30.0, retry=RetryPolicy(attempts=100, backoff_s=0.1, max_backoff_s=0.3)) as c:
            info = c.info()
            assert info.name == "tiny"
            assert c.act(random_obs(np.random.default_rng(12))).nfe > 0
        with (
            PolicyClient(f"grpc://127.0.0.1:{_free_port()}", timeout=0.5, retry=RetryPolicy(attempts=2, backoff_s=0.05)) as c,
            pytest.raises(Unavailable),
        ):
            c.info()  # bounded: nobody listens there
    finally:
        t.join()
        if "s" in holder:
            holder["s"].stop()


def test_drain_lets_in_flight_requests_finish(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"])
    obs = random_obs(np.random.default_rng(13))
    results: list = []
    try:
        s.server.engine.pause()
        clients = [PolicyClient(s.grpc_url, timeout=10) for _ in range(3)]
        threads = [threading.Thread(target=lambda c=c: results.append(c.act(obs, mode="fixed", steps=10))) for c in clients]
        for th in threads:
            th.start()
        wait_for(lambda: s.server.engine.inflight == 3, what="three requests admitted")
        stopping = s.drain()
        wait_for(lambda: not s.server.ready, what="readiness to turn false")
        assert httpx.get(s.http_url + "/readyz").status_code == 503  # not ready while draining
        with PolicyClient(s.grpc_url, retry=RetryPolicy(attempts=1)) as late, pytest.raises(Unavailable):
            late.act(obs)
        s.server.engine.resume()
        for th in threads:
            th.join(timeout=10)
        stopping.result(timeout=10)
        assert [r.nfe for r in results] == [10, 10, 10]
        for c in clients:
            c.close()
    finally:
        s.loop.call_soon_threadsafe(s.loop.stop)
        s.thread.join(timeout=10)
        assert not s.thread.is_alive()


def test_sigterm_stops_the_process_cleanly(tiny_checkpoint: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "d3p_server.cli", "--policy", f"tiny={tiny_checkpoint}", "--host", "127.0.0.1", "--grpc-port", "0", "--http-port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert "ready" in line, proc.stderr.read()
        http_port = int(line.split()[5].lstrip(":"))  # d3p-server ready: grpc :P  http :Q  engine pid N
        assert httpx.get(f"http://127.0.0.1:{http_port}/readyz").status_code == 200
        proc.terminate()
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_http_protobuf_body(server: ServerThread) -> None:
    obs = random_obs(np.random.default_rng(14))
    req = pb.ActRequest(observation=[codec.encode(k, v) for k, v in obs.items()], options=pb.ActOptions(mode=pb.MODE_FIXED, steps=3))
    r = httpx.post(server.http_url + "/v1/act", content=req.SerializeToString(), headers={"content-type": "application/x-protobuf"})
    assert r.status_code == 200 and r.json()["nfe"] == 3 and json.loads(r.text)["levels"] == [10, 7, 3, 0]


def test_grafana_dashboard_uses_only_exported_metrics(server: ServerThread) -> None:
    import re

    dash = json.loads((Path(__file__).resolve().parent.parent / "server" / "grafana" / "d3p-dashboard.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    used = {m for e in exprs for m in re.findall(r"\b(d3p_[a-z_]+)", e)}
    with PolicyClient(server.http_url) as c:
        c.act(random_obs(np.random.default_rng(15)))
    families = list(text_string_to_metric_families(httpx.get(server.http_url + "/metrics").text))
    exported = {s.name for f in families for s in f.samples} | {f.name for f in families} | {f.name + "_total" for f in families}
    missing = sorted(m for m in used if m not in exported and m.removesuffix("_bucket") not in exported)
    assert not missing, missing


@pytest.mark.slow
def test_a_burst_beyond_grpc_cores_pending_limit_gets_answers_not_cancels(tiny_checkpoint: Path) -> None:
    # gRPC core cancels calls waiting for a handler past 1000 (hard limit 3000) unless told otherwise;
    # a burst must meet admission control instead: answered or RESOURCE_EXHAUSTED, never CANCELLED.
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], max_inflight=64)
    obs = random_obs(np.random.default_rng(16))

    async def run() -> list:
        async with AsyncPolicyClient(s.grpc_url, timeout=60, retry=RetryPolicy(attempts=1)) as c:
            await c.info()
            return await asyncio.gather(*(c.act(obs, mode="fixed", steps=1) for _ in range(2500)), return_exceptions=True)

    try:
        results = asyncio.run(run())
    finally:
        s.stop()
    kinds = {type(r).__name__ for r in results}
    assert kinds <= {"ActResult", "Overloaded"}, [str(r) for r in results if type(r).__name__ not in ("ActResult", "Overloaded")][:3]
    assert "ActResult" in kinds


def test_runner_keeps_each_row_exact_while_the_batch_changes(tiny_checkpoint: Path) -> None:
    """Rows join mid-chain, finish at different steps, exceed the batch size and carry NFE bounds:
    the runner's kept batch must still give every row the in-process chunk."""
    from d3p_server.engine.runner import PolicyRunner
    from d3p_server.engine.scheduler import Row, Scheduler

    runner = PolicyRunner("tiny", tiny_checkpoint)
    sched = Scheduler(max_batch_size=3, max_inflight=64)
    rng = np.random.default_rng(5)
    kinds = [
        ("d3p", 10, 0, 0, "d3p"),
        ("fixed", 10, 0, 0, "fixed:10"),
        ("fixed", 3, 0, 0, "fixed:3"),
        ("d3p", 10, 4, 6, "d3p"),
        ("fixed", 10, 0, 4, "fixed:10"),
    ]
    rows, expected = [], {}
    for i in range(10):
        mode, steps, lo, hi, sampler = kinds[i % len(kinds)]
        obs = random_obs(rng)
        local, chain = runner.policy.sample(flat(obs), sampler, generator=torch.Generator().manual_seed(i), min_nfe=lo, max_nfe=hi)
        expected[f"r{i}"] = (local[0], chain.levels[0])
        rows.append(Row(f"r{i}", "tiny", mode, steps, 10, min_nfe=lo, max_nfe=hi, obs=flat(obs)[0], seed=i))
    done = {}
    step = 0
    while len(done) < len(rows):
        if step < len(rows):  # one new row joins every step
            sched.add(rows[step])
        plan = sched.schedule()
        outcome = runner.execute(plan)
        assert outcome.error is None
        for r in sched.update(plan, outcome):
            done[r.key] = (outcome.actions[r.key], list(r.levels))
        step += 1
    for rid, (actions, levels) in done.items():
        np.testing.assert_allclose(actions, expected[rid][0], atol=1e-5, err_msg=rid)
        assert levels == expected[rid][1], rid
    assert not runner._states  # every finished row's state is gone


def test_unseeded_rows_draw_distinct_noise_in_one_batch(tiny_checkpoint: Path) -> None:
    from d3p_server.engine.runner import PolicyRunner
    from d3p_server.engine.scheduler import Row, Scheduler

    runner = PolicyRunner("tiny", tiny_checkpoint)
    sched = Scheduler(max_batch_size=8, max_inflight=8)
    obs = flat(random_obs(np.random.default_rng(17)))[0]
    for i in range(4):  # the same observation, no seed, fixed 3 steps: only the noise differs
        sched.add(Row(f"u{i}", "tiny", "fixed", 3, 10, obs=obs, seed=None))
    sched.add(Row("s", "tiny", "fixed", 3, 10, obs=obs, seed=5))
    done: dict = {}
    while len(done) < 5:
        plan = sched.schedule()
        outcome = runner.execute(plan)
        for r in sched.update(plan, outcome):
            done[r.key] = outcome.actions[r.key]
    unseeded = [done[f"u{i}"] for i in range(4)]
    assert all(not np.allclose(unseeded[i], unseeded[j]) for i in range(4) for j in range(i + 1, 4))
    local, _ = runner.policy.sample(obs[None], "fixed:3", generator=torch.Generator().manual_seed(5))
    np.testing.assert_allclose(done["s"], local[0], atol=1e-5)  # a seeded row in the same batch is exact


def test_latency_objective_caps_d3p_nfe_and_says_so(tiny_checkpoint: Path) -> None:
    # An objective no step time can meet at 10 levels: every d3p chain after the first step is capped.
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], slo_p99_ms=0.5)
    rng = np.random.default_rng(18)
    try:
        with PolicyClient(s.grpc_url) as c:
            d3p = [c.act(random_obs(rng), mode="d3p", seed=i) for i in range(10)]
            fixed = c.act(random_obs(rng), mode="fixed", steps=10)
            owed = c.act(random_obs(rng), mode="d3p", min_nfe=5)
        capped = [r for r in d3p if r.nfe_cap]
        assert len(capped) >= 8
        assert all(1 <= r.nfe_cap < 10 and r.nfe <= r.nfe_cap for r in capped)
        assert fixed.nfe == 10 and fixed.nfe_cap == 0  # fixed-K rows keep their K
        assert owed.nfe >= 5  # never below a request's own min_nfe
        assert 1 <= metric(s.http_url, "d3p_nfe_cap") < 10
    finally:
        s.stop()


def test_metrics_carry_build_info_and_process_metrics_and_pass_promtool(server: ServerThread) -> None:
    import shutil

    text = httpx.get(server.http_url + "/metrics").text
    samples = [s for f in text_string_to_metric_families(text) for s in f.samples]
    build = [s.labels for s in samples if s.name == "d3p_build_info"]
    assert build and build[0]["policy"] == "tiny" and len(build[0]["checkpoint_digest"]) == 64 and build[0]["version"]
    names = {s.name for s in samples}
    assert {"process_cpu_seconds_total", "d3p_engine_process_cpu_seconds_total", "python_info"} <= names  # both processes
    promtool = shutil.which("promtool")
    if promtool is None:  # CI installs it (Debian's prometheus package); a bare checkout may not have it
        pytest.skip("promtool is not installed (Debian package prometheus)")
    r = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_round_robin_and_keepalive_channels_answer(server: ServerThread) -> None:
    """load_balancing resolves the host with gRPC's dns:/// resolver (a headless Service's pods);
    keepalive pings every keepalive_s; the server accepts pings that often."""
    obs = random_obs(np.random.default_rng(17))
    with PolicyClient(server.grpc_url, load_balancing="round_robin", keepalive_s=5) as c:
        assert c.act(obs, mode="fixed", steps=2).nfe == 2

    async def run_async() -> int:
        async with AsyncPolicyClient(server.grpc_url, load_balancing="pick_first", keepalive_s=None) as c:
            return (await c.act(obs, mode="fixed", steps=3)).nfe

    assert asyncio.run(run_async()) == 3
    with pytest.raises(ValueError, match="keepalive_s must be at least 5 seconds"):
        PolicyClient(server.grpc_url, keepalive_s=1)
    with pytest.raises(ValueError, match="load_balancing must be"):
        PolicyClient(server.grpc_url, load_balancing="random")


@pytest.mark.parametrize("scheme", ["grpc", "http"])
def test_one_deadline_covers_every_retry(scheme: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Retries stop at the call's timeout: the waits between tries never add up past it (ten tries
    with this policy would wait 0.05 + 0.1 + 0.2 + 0.4 + 0.8 + 1 + 1 + 1 + 1 s)."""
    import d3p_client.client as client_module

    waits: list[float] = []
    real_sleep = time.sleep
    monkeypatch.setattr(client_module.time, "sleep", lambda s: (waits.append(s), real_sleep(s)))
    url = f"{scheme}://127.0.0.1:{_free_port()}"  # nobody listens there: every try is UNAVAILABLE
    with PolicyClient(url, timeout=0.3, retry=RetryPolicy(attempts=10, backoff_s=0.05, max_backoff_s=1.0)) as c:
        with pytest.raises(Unavailable):
            c.info()
    assert waits and sum(waits) < 0.3 and len(waits) < 9, waits
