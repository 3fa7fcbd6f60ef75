"""The Open Inference Protocol (KServe v2) endpoints, driven by Triton's own client (tritonclient)
over HTTP and gRPC: the same chunks as ``d3p.v1``, the same validation, errors, metrics and token."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from conftest import KEYS, SHAPES, ServerThread, metric, random_obs, self_signed_cert
from prometheus_client.parser import text_string_to_metric_families
from tritonclient.utils import InferenceServerException

from d3p_client import PolicyClient


def _client(server: ServerThread, transport: str, **kw):
    if transport == "grpc":
        return tgrpc.InferenceServerClient(f"127.0.0.1:{server.server.grpc_port}", **kw)
    return thttp.InferenceServerClient(f"127.0.0.1:{server.server.http_port}", **kw)


def _inputs(transport: str, obs: dict[str, np.ndarray], batch: bool = False, binary: bool = True, dtype=np.float32) -> list:
    mod = tgrpc if transport == "grpc" else thttp
    out = []
    for k in KEYS:
        a = obs[k].astype(dtype)[None] if batch else obs[k].astype(dtype)
        t = mod.InferInput(k, list(a.shape), "FP32" if dtype == np.float32 else "FP64")
        if transport == "grpc":
            t.set_data_from_numpy(a)
        else:
            t.set_data_from_numpy(a, binary_data=binary)
        out.append(t)
    return out


def _params(result, transport: str) -> dict:
    if transport == "http":
        return result.get_response()["parameters"]
    p = result.get_response().parameters
    return {k: getattr(v, v.WhichOneof("parameter_choice")) for k, v in p.items()}


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_health_and_metadata(server: ServerThread, transport: str) -> None:
    c = _client(server, transport)
    assert c.is_server_live() and c.is_server_ready() and c.is_model_ready("tiny")
    as_json = {"as_json": True} if transport == "grpc" else {}  # tritonclient.grpc answers messages otherwise
    meta = c.get_model_metadata("tiny", **as_json)
    assert meta["name"] == "tiny" and meta["versions"] == ["1"]
    assert [(i["name"], [int(d) for d in i["shape"]], i["datatype"]) for i in meta["inputs"]] == [(k, SHAPES[k], "FP32") for k in KEYS]
    assert [o["name"] for o in meta["outputs"]] == ["actions", "nfe", "levels"]
    assert c.get_server_metadata(**as_json)["name"] == "d3p"
    with pytest.raises(InferenceServerException, match="no model named 'nope'"):
        c.get_model_metadata("nope")
    with pytest.raises(InferenceServerException, match="no version '2'"):
        c.get_model_metadata("tiny", model_version="2")


@pytest.mark.parametrize("transport", ["grpc", "http"])
@pytest.mark.parametrize(("params", "batch", "binary"), [({"mode": "fixed", "steps": 3}, False, True), ({"mode": "d3p"}, True, False)])
def test_infer_equals_d3p_v1(server: ServerThread, transport: str, params: dict, batch: bool, binary: bool) -> None:
    """The same observation and seed give the same chunk, NFE and levels as the d3p.v1 API."""
    rng = np.random.default_rng(1)
    c = _client(server, transport)
    with PolicyClient(server.grpc_url) as d3p:
        for seed in range(2):
            obs = random_obs(rng)
            want = d3p.act(obs, seed=seed, mode=params["mode"], steps=params.get("steps", 0))
            outputs = None
            if transport == "http":
                outputs = [thttp.InferRequestedOutput(n, binary_data=binary) for n in ("actions", "nfe", "levels")]
            r = c.infer("tiny", _inputs(transport, obs, batch=batch, binary=binary), outputs=outputs, parameters={**params, "seed": seed})
            actions = r.as_numpy("actions")
            assert actions.shape == ((1, 4, 7) if batch else (4, 7)) and actions.dtype == np.float32
            np.testing.assert_array_equal(actions.reshape(4, 7), want.actions)
            assert int(r.as_numpy("nfe")[0]) == want.nfe and r.as_numpy("levels").tolist() == list(want.levels)
            p = _params(r, transport)
            assert p["policy"] == "tiny" and p["mode"] == params["mode"] and p["act_steps"] == 4
            assert p["total_ms"] >= p["compute_ms"] >= 0 and p["checkpoint_digest"] == want.checkpoint_digest


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_float64_inputs_and_requested_outputs(server: ServerThread, transport: str) -> None:
    c = _client(server, transport)
    obs = random_obs(np.random.default_rng(2))
    outputs = [(tgrpc if transport == "grpc" else thttp).InferRequestedOutput("nfe")]
    r = c.infer("tiny", _inputs(transport, obs, dtype=np.float64), outputs=outputs, parameters={"mode": "fixed", "steps": 2})
    assert r.as_numpy("nfe").tolist() == [2] and r.as_numpy("actions") is None


@pytest.mark.parametrize("transport", ["grpc", "http"])
@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda obs: {**obs, "object": obs["object"][:5]}, r"inputs\['object'\]: shape must be \[10\] or \[1, 10\], got \[5\]"),
        (lambda obs: {k: v for k, v in obs.items() if k != "object"}, r"inputs\['object'\]: missing"),
        (lambda obs: {**obs, "extra": np.zeros(2, np.float32)}, r"inputs\['extra'\]: unknown input"),
        (lambda obs: {**obs, "object": np.full(10, 1e9, np.float32)}, r"observation\['object'\]: element 0 = 1e\+09 is outside the range"),
        (lambda obs: {**obs, "object": np.full(10, np.nan, np.float32)}, r"observation\['object'\]: contains NaN or Inf"),
    ],
)
def test_bad_inputs_are_named(server: ServerThread, transport: str, change, message: str) -> None:
    c = _client(server, transport)
    obs = change(random_obs(np.random.default_rng(3)))
    mod = tgrpc if transport == "grpc" else thttp
    inputs = []
    for k, a in obs.items():
        t = mod.InferInput(k, list(a.shape), "FP32")
        t.set_data_from_numpy(a)
        inputs.append(t)
    with pytest.raises(InferenceServerException, match=message) as e:
        c.infer("tiny", inputs)
    assert e.value.status() in ("400", "StatusCode.INVALID_ARGUMENT")


@pytest.mark.parametrize("transport", ["grpc", "http"])
@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"mode": "fast"}, r"options.mode: must be 'd3p', 'fixed', 'cp' or 'falcon', got 'fast'"),
        ({"mode": "fixed", "steps": 11}, r"options.steps: must be in 1..10"),
        ({"steps": "3"}, r"parameters\['steps'\]: must be an integer, got str"),
        ({"speed": 1}, r"parameters\['speed'\]: unknown parameter"),
    ],
)
def test_bad_parameters_are_named(server: ServerThread, transport: str, params: dict, message: str) -> None:
    c = _client(server, transport)
    with pytest.raises(InferenceServerException, match=message):
        c.infer("tiny", _inputs(transport, random_obs(np.random.default_rng(4))), parameters=params)


def test_http_raw_json_and_errors(server: ServerThread) -> None:
    """Plain JSON without tritonclient: nested data, the error body, an unknown model and a bad body."""
    obs = random_obs(np.random.default_rng(5))
    body = {
        "id": "r-1",
        "parameters": {"mode": "fixed", "steps": 2},
        "inputs": [{"name": k, "shape": [1, *SHAPES[k]], "datatype": "FP32", "data": [obs[k].tolist()]} for k in KEYS],
    }
    r = httpx.post(server.http_url + "/v2/models/tiny/versions/1/infer", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["id"] == "r-1" and out["model_name"] == "tiny" and out["parameters"]["mode"] == "fixed"
    assert {o["name"]: o["shape"] for o in out["outputs"]} == {"actions": [1, 4, 7], "nfe": [1], "levels": [3]}
    assert httpx.post(server.http_url + "/v2/models/nope/infer", json=body).json() == {"error": "no model named 'nope'; loaded: tiny"}
    bad = httpx.post(server.http_url + "/v2/models/tiny/infer", content=b"{not json")
    assert bad.status_code == 400 and "not JSON" in bad.json()["error"]
    short = httpx.post(
        server.http_url + "/v2/models/tiny/infer",
        content=json.dumps({"inputs": [{"name": "object", "shape": [10], "datatype": "FP32", "parameters": {"binary_data_size": 40}}]}),
    )
    assert short.status_code == 400 and "binary_data_size 40 does not fit" in short.json()["error"]
    assert httpx.get(server.http_url + "/v2/health/ready").json() == {"ready": True}


def test_requests_are_counted_by_protocol(server: ServerThread) -> None:
    obs = random_obs(np.random.default_rng(6))
    before = {t: metric(server.http_url, "d3p_requests_total", transport=t, status="ok") for t in ("kserve_grpc", "kserve_http")}
    for transport in ("grpc", "http"):
        _client(server, transport).infer("tiny", _inputs(transport, obs), parameters={"mode": "fixed", "steps": 1})
    after = {t: metric(server.http_url, "d3p_requests_total", transport=t, status="ok") for t in ("kserve_grpc", "kserve_http")}
    assert after == {t: before[t] + 1 for t in before}
    bad_before = metric(server.http_url, "d3p_requests_total", transport="kserve_http", status="invalid_argument")
    httpx.post(server.http_url + "/v2/models/tiny/infer", json={"inputs": []})
    assert metric(server.http_url, "d3p_requests_total", transport="kserve_http", status="invalid_argument") == bad_before + 1


def test_token_guards_infer_but_not_health(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], token="s3cret")
    obs = random_obs(np.random.default_rng(7))
    try:
        for transport in ("grpc", "http"):
            c = _client(s, transport)
            assert c.is_server_live() and c.is_server_ready()  # probes stay open
            with pytest.raises(InferenceServerException, match="missing or wrong bearer token"):
                c.infer("tiny", _inputs(transport, obs))
            r = c.infer(
                "tiny", _inputs(transport, obs), headers={"authorization": "Bearer s3cret"}, parameters={"mode": "fixed", "steps": 2}
            )
            assert r.as_numpy("nfe").tolist() == [2]
        text = s.server.service.metrics.exposition().decode()  # /metrics itself needs the token here
        denied = {
            smp.labels["transport"]: smp.value
            for fam in text_string_to_metric_families(text)
            for smp in fam.samples
            if smp.name == "d3p_requests_total" and smp.labels["status"] == "unauthenticated"
        }
        assert denied == {"kserve_grpc": 1.0, "kserve_http": 1.0}
    finally:
        s.stop()


def test_reflection_describes_the_wire(server: ServerThread) -> None:
    """A reflecting client (as grpcurl is) lists every service and, from the descriptors alone, builds
    a ModelInfer request under the protocol's ``inference`` names that the server answers."""
    import grpc
    from google.protobuf import message_factory
    from google.protobuf.descriptor_pool import DescriptorPool
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

    rng = np.random.default_rng(3)
    with grpc.insecure_channel(f"127.0.0.1:{server.server.grpc_port}") as channel:
        db = ProtoReflectionDescriptorDatabase(channel)
        assert set(db.get_services()) == {
            "d3p.v1.PolicyService",
            "grpc.health.v1.Health",
            "grpc.reflection.v1alpha.ServerReflection",
            "inference.GRPCInferenceService",
        }
        pool = DescriptorPool(db)
        assert [m.name for m in pool.FindServiceByName("d3p.v1.PolicyService").methods][:1] == ["Act"]
        infer = pool.FindServiceByName("inference.GRPCInferenceService").methods_by_name["ModelInfer"]
        assert infer.input_type.full_name == "inference.ModelInferRequest"
        request_cls = message_factory.GetMessageClass(infer.input_type)
        response_cls = message_factory.GetMessageClass(infer.output_type)
        obs = random_obs(rng)
        request = request_cls(model_name="tiny")
        request.parameters["mode"].string_param = "fixed"
        request.parameters["steps"].int64_param = 4
        request.parameters["seed"].int64_param = 5
        for k in KEYS:
            request.inputs.add(name=k, datatype="FP32", shape=SHAPES[k])
            request.raw_input_contents.append(obs[k].astype("<f4").tobytes())
        call = channel.unary_unary(
            "/inference.GRPCInferenceService/ModelInfer",
            request_serializer=request_cls.SerializeToString,
            response_deserializer=response_cls.FromString,
        )
        response = call(request, timeout=30)
    outputs = {o.name: (list(o.shape), raw) for o, raw in zip(response.outputs, response.raw_output_contents, strict=True)}
    assert outputs["nfe"][0] == [1] and np.frombuffer(outputs["nfe"][1], "<i4").tolist() == [4]
    with PolicyClient(server.grpc_url) as c:
        want = c.act(obs, mode="fixed", steps=4, seed=5)
    assert outputs["actions"][0] == list(want.actions.shape)
    np.testing.assert_array_equal(np.frombuffer(outputs["actions"][1], "<f4").reshape(want.actions.shape), want.actions)


def test_tritonclient_over_tls(tiny_checkpoint: Path, tmp_path: Path) -> None:
    """Triton's clients, given the server's certificate, infer over TLS on both transports; an
    HTTP client that does not trust the certificate is refused."""
    import ssl

    key, cert = self_signed_cert(tmp_path)
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], tls_cert=cert, tls_key=key)
    obs = random_obs(np.random.default_rng(12))
    try:
        with PolicyClient(f"grpcs://localhost:{s.server.grpc_port}", root_certificates=cert.read_bytes()) as d3p:
            want = d3p.act(obs, mode="fixed", steps=2, seed=1)
        clients = {
            "grpc": tgrpc.InferenceServerClient(f"localhost:{s.server.grpc_port}", ssl=True, root_certificates=str(cert)),
            "http": thttp.InferenceServerClient(
                f"localhost:{s.server.http_port}",
                ssl=True,
                ssl_context_factory=lambda: ssl.create_default_context(cafile=str(cert)),
            ),
        }
        for transport, c in clients.items():
            assert c.is_server_ready()
            r = c.infer("tiny", _inputs(transport, obs), parameters={"mode": "fixed", "steps": 2, "seed": 1})
            np.testing.assert_array_equal(r.as_numpy("actions"), want.actions)
            assert int(r.as_numpy("nfe")[0]) == 2
        untrusting = thttp.InferenceServerClient(f"localhost:{s.server.http_port}", ssl=True, connection_timeout=5)
        with pytest.raises(ssl.SSLError, match="CERTIFICATE_VERIFY_FAILED"):
            untrusting.is_server_live()
    finally:
        s.stop()
