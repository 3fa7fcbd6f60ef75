"""The openpi-compatible websocket endpoint, driven by openpi's own client (openpi-client on PyPI):
metadata on connect, the same chunks as d3p.v1, errors as text frames on a connection that stays
open, the token on the handshake, and a robosuite episode through openpi's ActionChunkBroker."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets.sync.client
from conftest import KEYS, ServerThread, metric, random_obs
from openpi_client import msgpack_numpy
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from d3p_client import PolicyClient

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ws_server(tiny_checkpoint: Path):
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], openpi_port=0)
    yield s
    s.stop()


def _policy(s: ServerThread, **kw) -> WebsocketClientPolicy:
    assert s.server.openpi is not None
    return WebsocketClientPolicy("127.0.0.1", s.server.openpi.port, **kw)


def test_metadata_and_chunks_equal_d3p_v1(ws_server: ServerThread) -> None:
    client = _policy(ws_server)
    meta = client.get_server_metadata()
    assert meta["server"] == "d3p" and meta["default_policy"] == "tiny"
    assert [o["name"] for o in meta["policy"]["observation"]] == list(KEYS)
    rng = np.random.default_rng(0)
    with PolicyClient(ws_server.grpc_url) as d3p:
        for seed, prefix in ((0, ""), (1, "observation/")):
            obs = random_obs(rng)
            want = d3p.act(obs, mode="fixed", steps=3, seed=seed)
            out = client.infer(
                {
                    **{prefix + k: v for k, v in obs.items()},
                    "prompt": "lift the cube",
                    "options": {"mode": "fixed", "steps": 3, "seed": seed},
                }
            )
            np.testing.assert_array_equal(out["actions"], want.actions)
            assert out["actions"].dtype == np.float32 and out["nfe"] == 3 and out["levels"] == list(want.levels)
            assert out["act_steps"] == 4 and out["policy"] == "tiny" and out["policy_timing"]["total_ms"] > 0
            assert out["server_timing"]["infer_ms"] > 0
        flat = np.concatenate([obs[k] for k in KEYS])  # the whole observation as openpi's "state"
        out = client.infer({"observation/state": flat, "options": {"mode": "fixed", "steps": 3, "seed": 1}})
        np.testing.assert_array_equal(out["actions"], want.actions)
        assert "prev_total_ms" in out["server_timing"]  # from the second message on, as openpi's server


@pytest.mark.parametrize(
    ("message", "error"),
    [
        ({"object": np.zeros(5, np.float32)}, "observation['object']: shape must be [10], got [5]"),
        ({"nope": np.zeros(2, np.float32)}, "observation['nope']: unknown key"),
        ({"options": {"mode": "fast"}}, "options.mode: must be 'd3p', 'fixed', 'cp' or 'falcon', got 'fast'"),
        ({"options": {"speed": 1}}, "options['speed']: unknown option"),
        ({"object": np.full(10, np.nan, np.float32)}, "observation['object']: contains NaN or Inf"),
    ],
)
def test_bad_messages_get_an_error_and_the_connection_stays_open(ws_server: ServerThread, message: dict, error: str) -> None:
    client = _policy(ws_server)
    obs = random_obs(np.random.default_rng(1))
    with pytest.raises(RuntimeError, match=error.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")):
        client.infer({**obs, **message})
    assert client.infer(obs)["nfe"] >= 1  # the same connection answers the next message


def test_undecodable_frames_are_refused_and_counted(ws_server: ServerThread) -> None:
    before = metric(ws_server.http_url, "d3p_undecodable_requests_total", transport="openpi")
    assert ws_server.server.openpi is not None
    with websockets.sync.client.connect(f"ws://127.0.0.1:{ws_server.server.openpi.port}", compression=None) as ws:
        msgpack_numpy.unpackb(ws.recv())  # the metadata
        ws.send(b"\xc1")  # a byte msgpack never uses
        assert ws.recv().startswith("message: not a msgpack observation")
        bogus = {b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4", b"shape": [10]}
        ws.send(msgpack_numpy.packb({"object": bogus}))
        assert "does not match its 3 bytes" in ws.recv()
        ws.send("text")
        assert "must be a binary msgpack frame" in ws.recv()
    assert metric(ws_server.http_url, "d3p_undecodable_requests_total", transport="openpi") == before + 1
    assert httpx.get(f"http://127.0.0.1:{ws_server.server.openpi.port}/healthz").status_code == 200


def test_token_on_the_handshake(tiny_checkpoint: Path) -> None:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], openpi_port=0, token="s3cret")
    try:
        assert s.server.openpi is not None
        with pytest.raises(websockets.exceptions.InvalidStatus, match="401"):
            websockets.sync.client.connect(f"ws://127.0.0.1:{s.server.openpi.port}")
        obs = random_obs(np.random.default_rng(2))
        assert _policy(s, api_key="s3cret").infer(obs)["nfe"] >= 1  # openpi's "Api-Key" header
    finally:
        s.stop()


@pytest.mark.slow
def test_openpi_client_drives_a_robosuite_episode() -> None:
    """openpi's ActionChunkBroker over the bundled Lift BC policy: one request per 4 steps."""
    from d3p_sim import TaskEnv, observation

    s = ServerThread(policies=[f"lift-bc={ROOT / 'checkpoints' / 'lift-bc'}"], openpi_port=0)
    env = TaskEnv("lift")
    try:
        broker = ActionChunkBroker(_policy(s), action_horizon=4)
        env.reset(seed=100_000)
        before = metric(s.http_url, "d3p_requests_total", transport="openpi", status="ok")
        success = False
        for t in range(120):
            # seeded chains (the broker asks every 4th step), so the episode is the same on every run
            obs = {f"observation/{k}": v for k, v in observation(env.obs_dict).items()}
            step = broker.infer({**obs, "options": {"seed": t}})
            assert step["actions"].shape == (7,)  # one action of the chunk per step
            _, _, done = env.step(step["actions"])
            success = success or done
        assert metric(s.http_url, "d3p_requests_total", transport="openpi", status="ok") == before + 30
        assert success, "lift-bc lifts the cube within 120 steps from this seed"
    finally:
        env.close()
        s.stop()


def test_a_connection_is_a_falcon_stream(ws_server: ServerThread) -> None:
    """Mode falcon continues the connection's earlier chains; a new connection starts afresh."""
    rng = np.random.default_rng(4)
    options = {"mode": "falcon", "seed": 2, "falcon_epsilon": 1e9, "falcon_kappa": 0.001}
    client = _policy(ws_server)
    nfe = [client.infer({**random_obs(rng), "options": options})["nfe"] for _ in range(3)]
    assert nfe == [10, 2, 2]  # then the lowest buffered level: the selection and one step
    assert _policy(ws_server).infer({**random_obs(rng), "options": options})["nfe"] == 10
