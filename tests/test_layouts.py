"""Both engine layouts (``--engine process`` and ``--engine inprocess``) serve what the policy
computes in-process, on all five transports: d3p.v1 over gRPC, POST /v1/act, KServe v2 over gRPC
and HTTP, and the openpi websocket. Same observation and seed, same chunk, NFE and levels."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from conftest import KEYS, ServerThread, random_obs
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from d3p_client import PolicyClient
from d3p_policy import load_checkpoint

SAMPLERS = [("fixed", 3, "fixed:3"), ("d3p", 0, "d3p")]


@pytest.fixture(scope="module", params=["process", "inprocess"])
def layout_server(request: pytest.FixtureRequest, tiny_checkpoint: Path) -> Iterator[ServerThread]:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], openpi_port=0, engine=request.param)
    yield s
    s.stop()


def _grpc(s: ServerThread, obs: dict, mode: str, steps: int, seed: int) -> tuple[np.ndarray, int, list[int]]:
    with PolicyClient(s.grpc_url) as c:
        r = c.act(obs, mode=mode, steps=steps, seed=seed)
    return r.actions, r.nfe, list(r.levels)


def _http(s: ServerThread, obs: dict, mode: str, steps: int, seed: int) -> tuple[np.ndarray, int, list[int]]:
    body = {"observation": {k: v.tolist() for k, v in obs.items()}, "options": {"mode": mode, "steps": steps, "seed": seed}}
    r = httpx.post(s.http_url + "/v1/act", json=body).json()
    return np.asarray(r["actions"], np.float32), r["nfe"], r["levels"]


def _kserve(transport: str):
    def call(s: ServerThread, obs: dict, mode: str, steps: int, seed: int) -> tuple[np.ndarray, int, list[int]]:
        mod = tgrpc if transport == "grpc" else thttp
        port = s.server.grpc_port if transport == "grpc" else s.server.http_port
        c = mod.InferenceServerClient(f"127.0.0.1:{port}")
        inputs = []
        for k in KEYS:
            t = mod.InferInput(k, list(obs[k].shape), "FP32")
            t.set_data_from_numpy(obs[k].astype(np.float32))
            inputs.append(t)
        r = c.infer("tiny", inputs, parameters={"mode": mode, "steps": steps, "seed": seed})
        return r.as_numpy("actions"), int(r.as_numpy("nfe")[0]), r.as_numpy("levels").tolist()

    return call


def _openpi(s: ServerThread, obs: dict, mode: str, steps: int, seed: int) -> tuple[np.ndarray, int, list[int]]:
    assert s.server.openpi is not None
    client = WebsocketClientPolicy("127.0.0.1", s.server.openpi.port)
    r = client.infer({**obs, "options": {"mode": mode, "steps": steps, "seed": seed}})
    return r["actions"], r["nfe"], r["levels"]


TRANSPORTS = {"grpc": _grpc, "http": _http, "kserve_grpc": _kserve("grpc"), "kserve_http": _kserve("http"), "openpi": _openpi}


@pytest.mark.parametrize("transport", list(TRANSPORTS))
def test_every_transport_serves_the_in_process_chunk(layout_server: ServerThread, transport: str, tiny_checkpoint: Path) -> None:
    policy = load_checkpoint(tiny_checkpoint)
    rng = np.random.default_rng(7)
    for seed in range(2):
        obs = random_obs(rng)
        flat = np.concatenate([obs[k].ravel() for k in policy.spec.obs_keys])[None]
        for mode, steps, sampler in SAMPLERS:
            actions, nfe, levels = TRANSPORTS[transport](layout_server, obs, mode, steps, seed)
            local, chain = policy.sample(flat, sampler, generator=torch.Generator().manual_seed(seed))
            np.testing.assert_allclose(actions, local[0], rtol=0, atol=1e-5, err_msg=f"{transport} {sampler}")
            assert nfe == int(chain.nfe[0]) and levels == chain.levels[0], (transport, sampler)


def test_the_layout_is_the_one_asked_for(layout_server: ServerThread) -> None:
    """The in-process engine runs in the server's own process; the engine process does not."""
    import os

    engine = layout_server.server.engine
    assert (engine.pid == os.getpid()) == (layout_server.settings.engine == "inprocess")
    state = layout_server.inspect()
    assert state.rows == 0 and not state.paused
