"""Regression tests for defects found by outside testing (issue 9): each reproduces one defect.

No non-finite action ever leaves the server; impossible shapes, undecodable bodies and huge names
get their named errors; tampered manifests are refused; every outcome reaches the metrics; the
OpenAPI schema resolves and documents what the server answers.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import torch
from conftest import KEYS, ServerThread, make_policy, metric, random_obs, wait_for
from prometheus_client.parser import text_string_to_metric_families

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb
from d3p_policy import CheckpointIncompatibleError, load_checkpoint, save_checkpoint

ZERO_OBS = {"object": [0.0] * 10, "robot0_eef_pos": [0.0] * 3, "robot0_eef_quat": [0.0, 0.0, 0.0, 1.0], "robot0_gripper_qpos": [0.0] * 2}


def _raw_act(port: int, body: bytes, timeout: float = 5.0) -> bytes:
    """An Act call with identity serializers: the bytes go on the wire as they are."""
    with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
        call = ch.unary_unary("/d3p.v1.PolicyService/Act", request_serializer=None, response_deserializer=None)
        return call(body, timeout=timeout)


def _act_pb(tensors: list, **opts) -> bytes:
    return pb.ActRequest(observation=tensors, options=pb.ActOptions(**opts)).SerializeToString()


def _good_tensors(rng: np.random.Generator) -> list:
    return [codec.encode(k, v) for k, v in random_obs(rng).items()]


# --- 1. extreme finite observations -------------------------------------------------------------
@pytest.mark.parametrize(
    "value",
    [
        "3.4e38",  # near float32's limit: overflowed to NaN actions inside the network
        "1e300",  # finite in float64, inf in float32
        "1" + "0" * 400,  # a 400-digit JSON integer: OverflowError on conversion
        "-2.5e6",  # merely absurd
    ],
)
def test_http_refuses_observations_far_outside_the_training_range(server: ServerThread, value: str) -> None:
    body = json.dumps({"observation": ZERO_OBS}).replace('"object": [0.0', f'"object": [{value}', 1)
    r = httpx.post(server.http_url + "/v1/act", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_argument" and err["field"] == "observation['object']"


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_grpc_refuses_observations_far_outside_the_training_range(server: ServerThread, dtype) -> None:
    rng = np.random.default_rng(0)
    tensors = _good_tensors(rng)
    big = np.zeros(10, dtype)
    big[3] = np.finfo(np.float32).max
    tensors[0] = codec.encode("object", big)
    with pytest.raises(grpc.RpcError) as e:
        _raw_act(server.server.grpc_port, _act_pb(tensors))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "observation['object']" in e.value.details() and "element 3" in e.value.details() and "obs_bound" in e.value.details()
    # The server still answers a valid request.
    assert pb.ActResponse.FromString(_raw_act(server.server.grpc_port, _act_pb(_good_tensors(rng)))).nfe > 0


def test_the_bound_is_a_setting(tiny_checkpoint: Path) -> None:
    obs = {k: list(v) for k, v in ZERO_OBS.items()}
    obs["object"] = [50.0] + [0.0] * 9
    narrow = ServerThread(policies=[f"tiny={tiny_checkpoint}"], obs_bound=5.0)
    wide = ServerThread(policies=[f"tiny={tiny_checkpoint}"], obs_bound=1e4)
    try:
        assert httpx.post(narrow.http_url + "/v1/act", json={"observation": obs}).status_code == 422
        r = httpx.post(wide.http_url + "/v1/act", json={"observation": obs})
        assert r.status_code == 200 and np.isfinite(r.json()["actions"]).all()
    finally:
        narrow.stop()
        wide.stop()


@pytest.fixture(scope="module")
def nan_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint whose network outputs NaN for every input (one poisoned bias)."""
    policy = make_policy(adaptor=False, seed=3)
    with torch.no_grad():
        last = [m for m in policy.model.modules() if isinstance(m, torch.nn.Linear)][-1]
        last.bias[0] = float("nan")
    return save_checkpoint(policy, tmp_path_factory.mktemp("nan") / "nan", provenance={"note": "NaN weights"})


def test_a_non_finite_chunk_is_an_error_never_ok(nan_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"nan={nan_checkpoint}"])
    rng = np.random.default_rng(1)
    try:
        with pytest.raises(grpc.RpcError) as e:
            _raw_act(s.server.grpc_port, _act_pb(_good_tensors(rng), mode=pb.MODE_FIXED, steps=2))
        assert e.value.code() == grpc.StatusCode.INTERNAL and "non-finite" in e.value.details()
        r = httpx.post(s.http_url + "/v1/act", json={"observation": {k: v.tolist() for k, v in random_obs(rng).items()}})
        assert r.status_code == 500 and "non-finite" in r.json()["error"]["message"]
        assert metric(s.http_url, "d3p_nonfinite_chunks_total", policy="nan") == 2
        assert metric(s.http_url, "d3p_requests_total", status="internal") == 2
        assert metric(s.http_url, "d3p_requests_total", status="ok") == 0
    finally:
        s.stop()


# --- 2. impossible tensor shapes ----------------------------------------------------------------
IMPOSSIBLE = [
    ([2**32, 2**32], b""),
    ([0, 2**62], b""),
    ([1] * 40, b"\0" * 4),
    ([2**62, 2**62, 2**62], b"\0" * 8),
]


@pytest.mark.parametrize(("shape", "data"), IMPOSSIBLE)
def test_codec_refuses_impossible_shapes_without_numpy_errors(shape: list, data: bytes) -> None:
    t = pb.Tensor(name="object", shape=shape, dtype=pb.DTYPE_FLOAT32, data=data)
    with pytest.raises(codec.TensorDecodeError) as e:
        codec.decode(t)
    assert e.value.field == "observation['object']"
    with pytest.raises(codec.TensorDecodeError, match=r"shape must be \[10\]|rank 40"):
        codec.decode(t, expected_shape=(10,))


@pytest.mark.parametrize(("shape", "data"), IMPOSSIBLE)
def test_impossible_shapes_are_invalid_argument_on_both_transports(server: ServerThread, shape: list, data: bytes) -> None:
    tensors = _good_tensors(np.random.default_rng(2))
    tensors[0] = pb.Tensor(name="object", shape=shape, dtype=pb.DTYPE_FLOAT32, data=data)
    body = _act_pb(tensors)
    with pytest.raises(grpc.RpcError) as e:
        _raw_act(server.server.grpc_port, body)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "observation['object']" in e.value.details()
    r = httpx.post(server.http_url + "/v1/act", content=body, headers={"content-type": "application/x-protobuf"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "observation['object']"


# --- 3. undecodable protobuf --------------------------------------------------------------------
def test_undecodable_protobuf_is_invalid_argument_with_rate_limited_logging(
    tiny_checkpoint: Path, caplog: pytest.LogCaptureFixture
) -> None:
    server = ServerThread(policies=[f"tiny={tiny_checkpoint}"])  # its own: the log limit is per server
    rng = random.Random(3)
    bodies = [b"\xff\xff\xff\xff"] + [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64))) for _ in range(200)]
    codes = []
    with caplog.at_level(logging.INFO), grpc.insecure_channel(f"127.0.0.1:{server.server.grpc_port}") as ch:
        call = ch.unary_unary("/d3p.v1.PolicyService/Act", request_serializer=None, response_deserializer=None)
        for body in bodies:
            try:
                call(body, timeout=5)
                codes.append(grpc.StatusCode.OK)
            except grpc.RpcError as e:
                codes.append(e.code())
    server.stop()
    assert grpc.StatusCode.UNKNOWN not in codes
    assert codes[0] == grpc.StatusCode.INVALID_ARGUMENT
    assert set(codes) <= {grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND}  # random bytes may parse
    undecodable = [r for r in caplog.records if "not a d3p.v1.ActRequest" in r.getMessage()]
    assert 1 <= len(undecodable) <= 2, len(undecodable)  # one line per 10 s, not one per request
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert all(r.exc_info is None and "\n" not in r.getMessage() for r in undecodable)


def test_undecodable_stream_and_info_requests_are_invalid_argument(server: ServerThread) -> None:
    with grpc.insecure_channel(f"127.0.0.1:{server.server.grpc_port}") as ch:
        stream = ch.stream_stream("/d3p.v1.PolicyService/StreamAct", request_serializer=None, response_deserializer=None)
        good = _act_pb(_good_tensors(np.random.default_rng(9)), mode=pb.MODE_FIXED, steps=2)
        # An undecodable message is answered with its error and the stream goes on.
        answers = [pb.ActResponse.FromString(a) for a in stream(iter([good, b"\xff\xff\xff", good]), timeout=5)]
        assert [a.nfe for a in answers] == [2, 0, 2]
        assert answers[1].error.code == "invalid_argument" and "not a serialized d3p.v1.ActRequest" in answers[1].error.message
        assert not answers[0].HasField("error") and not answers[2].HasField("error")
        for method in ("GetPolicyInfo", "ListPolicies"):
            call = ch.unary_unary(f"/d3p.v1.PolicyService/{method}", request_serializer=None, response_deserializer=None)
            with pytest.raises(grpc.RpcError) as e:
                call(b"\xff\xff\xff", timeout=5)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, method


def test_rate_limited_log_counts_what_it_drops(caplog: pytest.LogCaptureFixture) -> None:
    from d3p_server.wire.logutil import RateLimitedLog

    now = [0.0]
    limited = RateLimitedLog(logging.getLogger("test.limited"), interval_s=10.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="test.limited"):
        assert limited.warning("k", "first")
        assert not any(limited.warning("k", "again") for _ in range(99))
        assert limited.warning("other", "another key")
        now[0] = 10.5
        assert limited.warning("k", "later")
    assert [r.getMessage() for r in caplog.records] == ["first", "another key", "later (99 more like it in the last 10 s not logged)"]


# --- 4. echoed input is clipped -----------------------------------------------------------------
def test_huge_names_are_clipped_in_errors(server: ServerThread) -> None:
    rng = np.random.default_rng(4)
    with pytest.raises(grpc.RpcError) as e:
        _raw_act(server.server.grpc_port, _act_pb(_good_tensors(rng), policy="p" * 100_000))
    assert e.value.code() == grpc.StatusCode.NOT_FOUND and len(e.value.details()) < 1100
    tensors = [*_good_tensors(rng), codec.encode("k" * 100_000, np.zeros(1))]
    with pytest.raises(grpc.RpcError) as e:
        _raw_act(server.server.grpc_port, _act_pb(tensors))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and len(e.value.details()) < 1100
    r = httpx.post(server.http_url + "/v1/act", json={"observation": ZERO_OBS, "options": {"policy": "p" * 100_000}})
    assert r.status_code == 404 and len(r.json()["error"]["message"]) < 1100


# --- 5 and 6. manifests -------------------------------------------------------------------------
def _copy_checkpoint(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_manifest(d: Path, edit) -> None:
    m = json.loads((d / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))


def test_manifest_without_weights_is_incompatible(tiny_checkpoint: Path, tmp_path: Path) -> None:
    from d3p_server.engine.runner import PolicyRunner

    d = _copy_checkpoint(tiny_checkpoint, tmp_path / "c")
    _edit_manifest(d, lambda m: m.pop("weights"))
    with pytest.raises(CheckpointIncompatibleError, match="weights"):
        load_checkpoint(d)
    with pytest.raises(CheckpointIncompatibleError, match="weights"):
        PolicyRunner("x", d)
    _edit_manifest(d, lambda m: m.update(weights={"file": "model.safetensors", "bytes": "12"}))
    with pytest.raises(CheckpointIncompatibleError, match="weights"):
        load_checkpoint(d)


def test_weights_outside_the_checkpoint_directory_are_refused(tiny_checkpoint: Path, tmp_path: Path) -> None:
    other = _copy_checkpoint(tiny_checkpoint, tmp_path / "other")
    d = _copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")
    (d / "model.safetensors").unlink()
    _edit_manifest(d, lambda m: m["weights"].update(file="../other/model.safetensors"))
    with pytest.raises(CheckpointIncompatibleError, match="outside the checkpoint directory"):
        load_checkpoint(d)
    _edit_manifest(d, lambda m: m["weights"].update(file=str((other / "model.safetensors").resolve())))
    with pytest.raises(CheckpointIncompatibleError, match="outside the checkpoint directory"):
        load_checkpoint(d)
    # A symlink inside the directory that points outside it is refused as well.
    os.symlink(other / "model.safetensors", d / "model.safetensors")
    _edit_manifest(d, lambda m: m["weights"].update(file="model.safetensors"))
    with pytest.raises(CheckpointIncompatibleError, match="outside the checkpoint directory"):
        load_checkpoint(d)
    # A subdirectory inside is fine.
    (d / "model.safetensors").unlink()
    (d / "w").mkdir()
    shutil.copy(other / "model.safetensors", d / "w" / "model.safetensors")
    _edit_manifest(d, lambda m: m["weights"].update(file="w/model.safetensors"))
    assert load_checkpoint(d).spec.task == "lift"


# --- 7. every outcome in the metrics ------------------------------------------------------------
def test_every_outcome_is_counted_on_both_transports(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], token="t0k", max_inflight=1)
    auth = {"authorization": "Bearer t0k"}
    md = (("authorization", "Bearer t0k"),)
    rng = np.random.default_rng(5)
    obs_json = {k: v.tolist() for k, v in random_obs(rng).items()}
    port = s.server.grpc_port

    def grpc_act(body: bytes, metadata=md) -> grpc.StatusCode:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            call = ch.unary_unary("/d3p.v1.PolicyService/Act", request_serializer=None, response_deserializer=None)
            try:
                call(body, timeout=5, metadata=metadata)
                return grpc.StatusCode.OK
            except grpc.RpcError as e:
                return e.code()

    def http_act(body: dict, headers=auth) -> int:
        return httpx.post(s.http_url + "/v1/act", json=body, headers=headers).status_code

    try:
        good = _act_pb(_good_tensors(rng))
        assert grpc_act(good) == grpc.StatusCode.OK and http_act({"observation": obs_json}) == 200
        assert grpc_act(b"\xff\xff") == grpc.StatusCode.INVALID_ARGUMENT
        assert http_act({"observation": {**obs_json, "object": [0.0]}}) == 422
        for name in ("a", "b", "c"):  # unknown names must not become label values
            assert grpc_act(_act_pb(_good_tensors(rng), policy=name)) == grpc.StatusCode.NOT_FOUND
            assert http_act({"observation": obs_json, "options": {"policy": name}}) == 404
        assert grpc_act(good, metadata=()) == grpc.StatusCode.UNAUTHENTICATED
        assert http_act({"observation": obs_json}, headers={}) == 401
        s.server.engine.pause()
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            held = ch.unary_unary("/d3p.v1.PolicyService/Act", request_serializer=None, response_deserializer=None).future(
                good, timeout=10, metadata=md
            )
            wait_for(lambda: s.server.engine.inflight >= 1, what="the held request to be admitted")
            assert grpc_act(good) == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert http_act({"observation": obs_json}) == 429
            s.server.engine.resume()
            held.result(timeout=10)
        r = httpx.post(s.http_url + "/v1/act", content=b"{}", headers={**auth, "content-type": "text/plain"})
        assert r.status_code == 415
    finally:
        url = s.http_url
        families = list(text_string_to_metric_families(httpx.get(url + "/metrics", headers=auth).text))
        s.stop()
    counts: dict[tuple[str, str, str], float] = {}
    policies = set()
    for fam in families:
        for smp in fam.samples:
            if smp.name == "d3p_requests_total":
                key = (smp.labels["transport"], smp.labels["status"], smp.labels["policy"])
                counts[key] = counts.get(key, 0) + smp.value
                policies.add(smp.labels["policy"])
    assert policies <= {"tiny", ""}
    assert counts.get(("grpc", "ok", "tiny"), 0) == 2 and counts.get(("http", "ok", "tiny"), 0) == 1, counts  # + the held call
    for transport in ("grpc", "http"):
        assert sum(v for (t, st, _), v in counts.items() if t == transport and st == "invalid_argument") == 1, counts
        assert counts.get((transport, "not_found", ""), 0) == 3, counts
        assert counts.get((transport, "unauthenticated", ""), 0) == 1, counts
        assert counts.get((transport, "resource_exhausted", ""), 0) == 1, counts
    assert counts.get(("http", "unsupported_media_type", ""), 0) == 1, counts


def test_draining_requests_are_counted(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"])
    obs = {k: v.tolist() for k, v in random_obs(np.random.default_rng(6)).items()}
    s.server.service.accepting = False
    try:
        assert httpx.post(s.http_url + "/v1/act", json={"observation": obs}).status_code == 503
        assert metric(s.http_url, "d3p_requests_total", transport="http", status="unavailable") == 1
        assert metric(s.http_url, "d3p_rejected_total", reason="draining") == 1
    finally:
        s.server.service.accepting = True
        s.stop()


def test_dashboard_has_an_error_rate_panel() -> None:
    dash = json.loads((Path(__file__).resolve().parent.parent / "server" / "grafana" / "d3p-dashboard.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] if "error" in p["title"].lower() for t in p["targets"]]
    assert any('status!="ok"' in e and "d3p_requests_total" in e for e in exprs), exprs


# --- 8. the OpenAPI schema ----------------------------------------------------------------------
def _refs(node) -> list[str]:
    if isinstance(node, dict):
        return ([node["$ref"]] if isinstance(node.get("$ref"), str) else []) + [r for v in node.values() for r in _refs(v)]
    if isinstance(node, list):
        return [r for v in node for r in _refs(v)]
    return []


def test_openapi_references_resolve_and_errors_are_documented(server: ServerThread) -> None:
    schema = httpx.get(server.http_url + "/openapi.json").json()
    assert "$defs" not in json.dumps(schema)
    for ref in _refs(schema):
        node = schema
        for part in ref.removeprefix("#/").split("/"):
            node = node[part]  # KeyError: an unresolved reference
    act = schema["paths"]["/v1/act"]["post"]
    assert {"200", "401", "404", "415", "422", "429", "500", "503", "504"} <= set(act["responses"])
    assert set(act["requestBody"]["content"]) == {"application/json", "application/x-protobuf"}
    assert set(schema["paths"]["/metrics"]["get"]["responses"]["200"]["content"]) == {"text/plain"}


@pytest.mark.parametrize("ctype", ["text/plain", "application/xml", "multipart/form-data"])
def test_json_under_another_content_type_is_415(server: ServerThread, ctype: str) -> None:
    body = json.dumps({"observation": ZERO_OBS})
    r = httpx.post(server.http_url + "/v1/act", content=body, headers={"content-type": ctype})
    assert r.status_code == 415 and r.json()["error"]["code"] == "unsupported_media_type"


def test_timeout_header_must_be_a_positive_number(server: ServerThread) -> None:
    for value in ("abc", "nan", "inf", "-5", "0"):
        r = httpx.post(server.http_url + "/v1/act", json={"observation": ZERO_OBS}, headers={"x-d3p-timeout-ms": value})
        assert r.status_code == 422 and r.json()["error"]["field"] == "X-D3P-Timeout-Ms", value


def test_observation_keys_match_the_fixture() -> None:
    assert tuple(ZERO_OBS) == KEYS  # the hand-written bodies above use the conftest policy's keys


def test_schemathesis_finds_nothing(server: ServerThread, tmp_path: Path) -> None:
    """schemathesis against the served schema, bounded: every check but positive_data_acceptance.

    That one is left out because acceptance depends on the policy's observation keys, shapes and
    range (``obs_bound``), which a schema shared by every loaded policy does not express: a
    schema-valid ``{"observation": {}}`` is rightly a 422 naming the missing key.
    """
    import subprocess
    import sys

    exe = Path(sys.executable).parent / "schemathesis"
    r = subprocess.run(
        [str(exe), "run", f"{server.http_url}/openapi.json", "--checks", "all", "--exclude-checks", "positive_data_acceptance",
         "--max-examples", "25", "--workers", "1", "--seed", "1", "--no-color"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    tail = r.stdout[-3000:]
    assert r.returncode == 0, tail
    assert "Unresolvable" not in r.stdout and "failure" not in tail.splitlines()[-1], tail


def test_one_error_table_maps_every_outcome() -> None:
    from d3p_server.wire import errors

    classes = [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, errors.ServerError)]
    assert {c.status for c in classes} == set(errors.OUTCOMES) - {"ok", "unauthenticated"}  # auth is answered by its interceptor
    for o in errors.OUTCOMES.values():
        assert o.grpc in grpc.StatusCode.__members__, o
    documented = {200, 401, 404, 415, 422, 429, 500, 503, 504}
    assert {o.http for o in errors.OUTCOMES.values()} - {499} == documented  # 499: the caller is gone, nothing is sent
    assert errors.outcome_of(ValueError("bug")) == "internal" and errors.public_message(ValueError("secret")) == "internal error"


def test_the_request_path_imports_no_torch() -> None:
    """Validation, conversion and both transports run without torch: what a frontend process needs."""
    import subprocess
    import sys

    code = (
        "import sys, pkgutil, importlib\n"
        "import d3p_server.frontend, d3p_server.wire\n"
        "for pkg in (d3p_server.frontend, d3p_server.wire):\n"
        "    for m in pkgutil.iter_modules(pkg.__path__):\n"
        "        importlib.import_module(f'{pkg.__name__}.{m.name}')\n"
        "import d3p_server.launch, d3p_server.cli, d3p_server.supervisor, d3p_server.settings\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "assert not bad, bad[:5]\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]


def _imports(package_dir: Path) -> dict[str, set[str]]:
    """Every module of the package at ``package_dir`` and the modules of the same package it
    imports (at any depth of its code, lazy imports included), read with ``ast``."""
    import ast

    top = package_dir.name
    graph: dict[str, set[str]] = {}
    for path in package_dir.rglob("*.py"):
        parts = path.relative_to(package_dir.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        package = name if parts[-1] == "__init__" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith(top)}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    target = f"{base}.{node.module}" if node.module else base
                else:
                    target = node.module or ""
                if target.startswith(top):
                    deps.add(target)
                    deps |= {f"{target}.{a.name}" for a in node.names}  # ``from . import kserve``
        graph[name] = deps
    return {m: {d for d in deps if d in graph and d != m} for m, deps in graph.items()}


def _circles(graph: dict[str, set[str]]) -> list[str]:
    def reach(start: str) -> set[str]:
        seen, todo = set(), list(graph[start])
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo += graph[m]
        return seen

    return sorted(m for m in graph if m in reach(m) and not m.endswith("__init__"))


def _server_imports() -> dict[str, set[str]]:
    return _imports(Path(__file__).resolve().parent.parent / "server" / "d3p_server")


@pytest.mark.parametrize(
    "package",
    ["server/d3p_server", "policy/d3p_policy", "training/d3p_training", "client/d3p_client", "sim/d3p_sim", "loadtest/d3p_loadtest"],
)
def test_no_package_imports_itself_in_a_circle(package: str) -> None:
    graph = _imports(Path(__file__).resolve().parent.parent / package)
    assert graph and not _circles(graph), _circles(graph)


def test_the_wings_import_only_the_wire_layer_and_nothing_circles() -> None:
    """engine/ and frontend/ never import each other, wire/ imports neither (nor the launcher),
    and no module of the server reaches itself through its imports."""
    graph = _server_imports()
    assert any(m.startswith("d3p_server.engine.") for m in graph) and any(m.startswith("d3p_server.frontend.") for m in graph)

    def wing(m: str) -> str:
        parts = m.split(".")
        return parts[1] if len(parts) > 1 and parts[1] in ("wire", "engine", "frontend") else "top"

    allowed = {
        "wire": {"wire"},
        "engine": {"wire", "engine"},
        "frontend": {"wire", "frontend", "top"},
        "top": {"wire", "engine", "frontend", "top"},
    }
    wrong = sorted((m, d) for m, deps in graph.items() for d in deps if wing(d) not in allowed[wing(m)])
    assert not wrong, wrong
    leaf = {"d3p_server.settings"}  # the only top-level module a wing may read: it imports nothing of the server
    assert all(not graph[m] for m in leaf)
    wrong = sorted((m, d) for m, deps in graph.items() if wing(m) == "frontend" for d in deps if wing(d) == "top" and d not in leaf)
    assert not wrong, wrong

    assert not _circles(graph), _circles(graph)


@pytest.mark.parametrize("name", ["lift-d3p", "square-d3p-long", "can-d3p"])
def test_the_bound_normalises_as_the_checkpoint_does(name: str) -> None:
    """The request path's numpy normalisation (from the manifest) equals the policy's own."""
    from d3p_policy import read_manifest
    from d3p_server.wire.facts import PolicyFacts

    d = Path(__file__).resolve().parent.parent / "checkpoints" / name
    policy, facts = load_checkpoint(d), PolicyFacts.from_manifest(name, read_manifest(d), 20.0)
    rng = np.random.default_rng(0)
    lo, hi = policy.normalizer.obs_min.numpy(), policy.normalizer.obs_max.numpy()
    x = (lo + (hi - lo) * rng.uniform(-0.5, 1.5, size=(32, lo.size))).astype(np.float32)
    for a, b in policy.normalizer.quat_slices:  # flip half the quaternions: the hemisphere rule must agree
        x[::2, a:b] *= -1
    want = policy.normalizer.normalize_obs(torch.as_tensor(x)).numpy()
    got = facts.bound.normalized(x)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    assert facts.obs_dim == policy.spec.obs_dim and facts.num_levels == policy.schedule.num_levels


def test_the_fast_observation_path_takes_only_exact_float32_tensors(tiny_checkpoint: Path) -> None:
    """``PolicyFacts.float32_observation`` joins the bytes of float32 tensors of exactly the spec's
    keys and shapes (any order); anything else is None, i.e. decoded and checked the careful way."""
    from d3p_policy import read_manifest
    from d3p_server.wire.facts import PolicyFacts

    facts = PolicyFacts.from_manifest("tiny", read_manifest(tiny_checkpoint), 20.0)
    obs = random_obs(np.random.default_rng(2))
    tensors = [codec.encode(k, v) for k, v in obs.items()]
    want = np.concatenate([obs[k].ravel() for k in facts.obs_keys]).astype("<f4").tobytes()
    assert facts.float32_observation(tensors) == want
    assert facts.float32_observation(tensors[::-1]) == want
    cases = {
        "float64": [codec.encode(k, v.astype(np.float64)) if k == "object" else codec.encode(k, v) for k, v in obs.items()],
        "a key missing": tensors[1:],
        "a key twice": [tensors[0], *tensors[:-1]],
        "an unknown key": [*tensors[:-1], codec.encode("other", obs["robot0_gripper_qpos"])],
        "another shape": [codec.encode("object", obs["object"].reshape(2, 5)), *tensors[1:]],
        "bytes short": [pb.Tensor(name="object", shape=[10], dtype=pb.DTYPE_FLOAT32, data=b"\0" * 36), *tensors[1:]],
    }
    for what, ts in cases.items():
        assert facts.float32_observation(ts) is None, what


def test_a_frontend_bug_is_a_counted_internal_error_on_every_transport(tiny_checkpoint: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A bug in the request path (here: ``PolicyService.act`` raising) is answered on each of the five
    transports as that transport answers an internal error, without the exception's text, logged
    with its traceback, and counted once per request under its transport and the request's labels;
    the server goes on answering."""
    import tritonclient.grpc as tgrpc
    import tritonclient.http as thttp
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from tritonclient.utils import InferenceServerException

    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], openpi_port=0)
    obs = random_obs(np.random.default_rng(20))
    service = s.server.service
    real_act = service.act

    async def broken_act(req, timeout_s=None):
        raise RuntimeError("secret detail")

    try:
        service.act = broken_act  # type: ignore[method-assign]
        with caplog.at_level(logging.ERROR):
            with pytest.raises(grpc.RpcError) as e:
                _raw_act(s.server.grpc_port, _act_pb([codec.encode(k, v) for k, v in obs.items()], mode=pb.MODE_FIXED, steps=2))
            assert e.value.code() == grpc.StatusCode.INTERNAL and e.value.details() == "internal error"
            body = {"observation": {k: v.tolist() for k, v in obs.items()}, "options": {"mode": "fixed", "steps": 2}}
            r = httpx.post(s.http_url + "/v1/act", json=body)
            assert r.status_code == 500 and r.json()["error"]["message"] == "internal error"
            inputs = {}
            for name, mod in (("grpc", tgrpc), ("http", thttp)):
                inputs[name] = [mod.InferInput(k, list(obs[k].shape), "FP32") for k in KEYS]
                for t, k in zip(inputs[name], KEYS, strict=True):
                    t.set_data_from_numpy(obs[k])
            triton_grpc = tgrpc.InferenceServerClient(f"127.0.0.1:{s.server.grpc_port}")
            triton_http = thttp.InferenceServerClient(f"127.0.0.1:{s.server.http_port}")
            for client, name in ((triton_grpc, "grpc"), (triton_http, "http")):
                with pytest.raises(InferenceServerException, match="internal error") as te:
                    client.infer("tiny", inputs[name], parameters={"mode": "fixed", "steps": 2})
                assert "secret" not in str(te.value)
            assert s.server.openpi is not None
            openpi = WebsocketClientPolicy("127.0.0.1", s.server.openpi.port)
            with pytest.raises(RuntimeError, match="internal error") as oe:
                openpi.infer({**obs, "options": {"mode": "fixed", "steps": 2}})
            assert "secret" not in str(oe.value)
        failed = [r for r in caplog.records if r.levelno >= logging.ERROR and r.exc_info and "secret detail" in str(r.exc_info[1])]
        assert sorted(r.name for r in failed) == ["d3p.grpc", "d3p.http", "d3p.kserve_grpc", "d3p.kserve_http", "d3p.openpi"]
        for transport in ("grpc", "http", "kserve_grpc", "kserve_http", "openpi"):
            assert metric(s.http_url, "d3p_requests_total", transport=transport, policy="tiny", mode="fixed", status="internal") == 1
        service.act = real_act  # type: ignore[method-assign]
        assert openpi.infer({**obs, "options": {"mode": "fixed", "steps": 2}})["nfe"] == 2  # the same connection goes on
        assert metric(s.http_url, "d3p_requests_total", transport="openpi", status="ok") == 1
    finally:
        service.act = real_act  # type: ignore[method-assign]
        s.stop()
