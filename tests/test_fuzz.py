"""Seeded fuzzing of Act on both transports: thousands of malformed requests, each must get a
documented status (never gRPC UNKNOWN/INTERNAL, never HTTP 500), every chunk answered must be
finite, and afterwards the server must answer a valid request exactly as before.

The generator is a seeded ``random.Random`` (bounded, reproducible: a failure prints its case
index and kind). It mutates a valid request at every level: raw bytes, the protobuf encoding,
tensor headers and values, options, JSON structure and types, and Content-Type.
"""

from __future__ import annotations

import json
import math
import random
from collections import Counter

import grpc
import httpx
import numpy as np
import pytest
from conftest import KEYS, SHAPES, ServerThread

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb

N_CASES = 2500  # per transport
GRPC_OK = {"OK", "INVALID_ARGUMENT", "NOT_FOUND", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED"}
HTTP_OK = {200, 404, 415, 422, 429, 504}
SEED_OBS = {k: np.linspace(-0.5, 0.5, int(np.prod(SHAPES[k]))).astype(np.float32).reshape(SHAPES[k]) for k in KEYS}

pytestmark = pytest.mark.slow

WEIRD_FLOATS = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e300, 1e-320, 0.0, -0.0, 1.0, 2.5e6, 5e-324]
WEIRD_INTS = [0, 1, -1, 2**31, 2**32, 2**62, 2**63 - 1, -(2**63), 10**6]


def _tensor(rng: random.Random, key: str) -> pb.Tensor:
    return codec.encode(key, SEED_OBS[key])


def _mutate_tensor(rng: random.Random, t: pb.Tensor) -> str:
    kind = rng.choice(["shape", "rank", "dtype", "data_len", "values", "name", "huge_dims", "negative"])
    if kind == "shape":
        t.shape[:] = [rng.choice([0, 1, 2, 3, 9, 11, 19]) for _ in range(rng.randint(0, 3))]
    elif kind == "rank":
        t.shape[:] = [1] * rng.randint(9, 64)
    elif kind == "dtype":
        t.dtype = rng.choice([0, 3, 7, 2**20])
    elif kind == "data_len":
        t.data = t.data[: rng.randint(0, len(t.data))] if rng.random() < 0.5 else t.data + bytes(rng.randint(1, 9))
    elif kind == "values":
        a = np.frombuffer(t.data, np.float32).copy() if t.dtype == pb.DTYPE_FLOAT32 else np.frombuffer(t.data, np.float64).copy()
        with np.errstate(over="ignore"):  # 1e300 into float32 is inf: one of the values wanted
            for _ in range(rng.randint(1, 3)):
                a[rng.randrange(a.size)] = rng.choice(WEIRD_FLOATS) * rng.choice([1, -1])
        t.data = a.tobytes()
    elif kind == "name":
        t.name = rng.choice(["", "x" * rng.randint(1, 5000), "objéct", "robot0_eef_pos ", "\x00", t.name.upper()])
    elif kind == "huge_dims":
        t.shape[:] = [rng.choice(WEIRD_INTS[3:]) for _ in range(rng.randint(1, 4))]
    else:
        t.shape[:] = [-rng.randint(1, 2**40)]
    return "tensor." + kind


def _mutate_options(rng: random.Random, o: pb.ActOptions) -> str:
    kind = rng.choice(["steps", "nfe", "mode", "policy", "request_id", "seed"])
    if kind == "steps":
        o.mode, o.steps = pb.MODE_FIXED, rng.choice([0, 11, 12, 2**31, 2**32 - 1, rng.randint(1, 10)])
    elif kind == "nfe":
        o.max_nfe, o.min_nfe = rng.choice([0, 3, 11, 2**32 - 1]), rng.choice([0, 5, 11, 2**32 - 1])
    elif kind == "mode":
        o.mode = rng.choice([5, 6, 100, 2**20])  # values with no Mode name (3 and 4 are MODE_CP and MODE_FALCON)
    elif kind == "policy":
        o.policy = rng.choice(["nope", "p" * 100_000, "TINY", " tiny", "\u2603"])
    elif kind == "request_id":
        o.request_id = "r" * rng.choice([129, 10_000])
    else:
        o.seed = rng.choice([0, 2**63, 2**64 - 1])
    return "options." + kind


def malformed_act_request(rng: random.Random) -> tuple[bytes, str]:
    """One malformed serialized ActRequest and the name of what was done to it."""
    req = pb.ActRequest(observation=[_tensor(rng, k) for k in KEYS], options=pb.ActOptions(mode=pb.MODE_FIXED, steps=2, seed=1))
    kind = rng.choice(["bytes", "truncate", "flip", "tensor", "tensor", "options", "missing", "extra", "duplicate", "float64_huge"])
    if kind == "bytes":
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300))), kind
    if kind in ("truncate", "flip"):
        data = bytearray(req.SerializeToString())
        if kind == "truncate":
            return bytes(data[: rng.randrange(len(data))]), kind
        for _ in range(rng.randint(1, 8)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        return bytes(data), kind
    if kind == "tensor":
        kind = _mutate_tensor(rng, req.observation[rng.randrange(len(KEYS))])
    elif kind == "options":
        kind = _mutate_options(rng, req.options)
    elif kind == "missing":
        del req.observation[rng.randrange(len(KEYS))]
    elif kind == "extra":
        req.observation.append(codec.encode(rng.choice(["joint_pos", "object2", ""]), np.zeros(rng.randint(1, 7), np.float32)))
    elif kind == "duplicate":
        req.observation.append(_tensor(rng, rng.choice(KEYS)))
    else:
        a = np.zeros(10, np.float64)
        a[rng.randrange(10)] = rng.choice([1e300, -1e300, 1e39, 2.0**1000])
        req.observation[0].CopyFrom(codec.encode("object", a))
    return req.SerializeToString(), kind


def _json_value(rng: random.Random, depth: int = 0):
    r = rng.random()
    if depth > 3 or r < 0.3:
        return rng.choice([None, True, "x", 1, -1, 1.5, "1e400", [], {}])
    if r < 0.6:
        return [_json_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {rng.choice(["a", "observation", "options", "object"]): _json_value(rng, depth + 1) for _ in range(rng.randint(0, 3))}


def malformed_http_request(rng: random.Random) -> tuple[bytes, dict[str, str], str]:
    """(body, headers, kind): JSON mutations, protobuf mutations and wrong Content-Types."""
    r = rng.random()
    if r < 0.25:
        body, kind = malformed_act_request(rng)
        return body, {"content-type": "application/x-protobuf"}, "pb." + kind
    obs: dict = {k: SEED_OBS[k].tolist() for k in KEYS}
    doc: dict = {"observation": obs, "options": {"mode": "fixed", "steps": 2, "seed": 1}}
    kind = rng.choice(["value", "value", "shape", "key", "options", "structure", "text", "ctype", "bigint", "header"])
    headers = {"content-type": "application/json"}
    if kind == "value":
        key = rng.choice(KEYS)
        vals = list(obs[key])
        vals[rng.randrange(len(vals))] = rng.choice([*WEIRD_FLOATS[3:], "1", None, [1.0], {"a": 1}, True])
        obs[key] = vals
    elif kind == "shape":
        key = rng.choice(KEYS)
        obs[key] = rng.choice([[], [obs[key]], obs[key] * 2, [[1.0, 2.0], [3.0]], 5.0])
    elif kind == "key":
        if rng.random() < 0.5:
            obs.pop(rng.choice(KEYS))
        else:
            obs[rng.choice(["joint", "", "k" * 3000])] = [0.0]
    elif kind == "options":
        field, value = rng.choice(
            [("mode", "slow"), ("mode", 1), ("steps", -1), ("steps", 11), ("steps", 1.5), ("max_nfe", 99), ("min_nfe", "a"), ("seed", -5),
             ("seed", 2**64), ("timeout_ms", 0), ("timeout_ms", -1), ("request_id", "r" * 200), ("policy", "nope"), ("policy", None),
             ("bogus", 1)]
        )  # fmt: skip
        doc["options"][field] = value
    elif kind == "structure":
        doc = rng.choice([[], "observation", None, {"observation": _json_value(rng)}, {"options": {}}, _json_value(rng)])
    elif kind == "text":
        text = json.dumps(doc)
        cut = rng.randrange(len(text))
        return text[:cut].encode() + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 5))), headers, kind
    elif kind == "ctype":
        headers["content-type"] = rng.choice(["text/plain", "application/xml", "application/x-www-form-urlencoded", "image/png", ""])
    elif kind == "bigint":
        text = json.dumps(doc).replace("-0.5", "1" + "0" * rng.randint(300, 5000), 1)
        return text.encode(), headers, kind
    else:
        headers["x-d3p-timeout-ms"] = rng.choice(["abc", "nan", "-1", "0", "inf", "1e999"])
    return json.dumps(doc).encode(), headers, kind


def test_fuzz_grpc(server: ServerThread) -> None:
    rng = random.Random(20261214)
    counts: Counter = Counter()
    port = server.server.grpc_port
    valid = pb.ActRequest(observation=[codec.encode(k, SEED_OBS[k]) for k in KEYS], options=pb.ActOptions(mode=pb.MODE_D3P, seed=7))
    with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
        call = ch.unary_unary("/d3p.v1.PolicyService/Act", request_serializer=None, response_deserializer=None)
        before = codec.decode(pb.ActResponse.FromString(call(valid.SerializeToString(), timeout=10)).actions, "actions")
        for i in range(N_CASES):
            body, kind = malformed_act_request(rng)
            try:
                resp = pb.ActResponse.FromString(call(body, timeout=10))
                code = "OK"
                assert np.isfinite(codec.decode(resp.actions, "actions")).all(), (i, kind)
            except grpc.RpcError as e:
                code = e.code().name
            assert code in GRPC_OK, (i, kind, code)
            counts[code] += 1
        after = codec.decode(pb.ActResponse.FromString(call(valid.SerializeToString(), timeout=10)).actions, "actions")
    np.testing.assert_array_equal(after, before)
    print(f"\ngRPC fuzz, {N_CASES} malformed Act requests: {dict(counts.most_common())}")
    assert counts["INVALID_ARGUMENT"] > N_CASES // 2


def test_fuzz_http(server: ServerThread) -> None:
    rng = random.Random(20261215)
    counts: Counter = Counter()
    valid = {"observation": {k: SEED_OBS[k].tolist() for k in KEYS}, "options": {"mode": "d3p", "seed": 7}}
    with httpx.Client(base_url=server.http_url, timeout=10) as client:
        before = np.asarray(client.post("/v1/act", json=valid).json()["actions"])
        for i in range(N_CASES):
            body, headers, kind = malformed_http_request(rng)
            r = client.post("/v1/act", content=body, headers=headers)
            assert r.status_code in HTTP_OK, (i, kind, r.status_code, r.text[:300])
            if r.status_code == 200:
                if r.headers["content-type"].startswith("application/json"):
                    assert np.isfinite(r.json()["actions"]).all(), (i, kind)
            else:
                assert "error" in r.json() and r.json()["error"]["code"], (i, kind)
            counts[r.status_code] += 1
        after = np.asarray(client.post("/v1/act", json=valid).json()["actions"])
    np.testing.assert_array_equal(after, before)
    print(f"\nHTTP fuzz, {N_CASES} malformed Act requests: {dict(counts.most_common())}")
    assert counts[422] > N_CASES // 2


def test_generators_are_reproducible() -> None:
    a = [malformed_act_request(random.Random(5))[0] for _ in range(3)]
    b = [malformed_act_request(random.Random(5))[0] for _ in range(3)]
    assert a == b
