"""Shared fixtures: a small real checkpoint (with an adaptor) and a server on loopback ports."""

from __future__ import annotations

import asyncio
import csv
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import uvloop

from d3p_policy import AdaptorConfig, DiffusionPolicy, NetworkConfig, Normalizer, PolicySpec, save_checkpoint

KEYS = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
SHAPES = {"object": [10], "robot0_eef_pos": [3], "robot0_eef_quat": [4], "robot0_gripper_qpos": [2]}


def make_policy(adaptor: bool = True, hidden_dim: int = 64, seed: int = 0) -> DiffusionPolicy:
    """A Lift-shaped policy with random weights; the adaptor's head is randomised so strides vary."""
    torch.manual_seed(seed)
    spec = PolicySpec("lift", KEYS, SHAPES, 7, 4, 4)
    lo = np.random.default_rng(seed).normal(size=19).astype(np.float32) - 1.0
    norm = Normalizer(lo, lo + 2.0, -np.ones(7, np.float32), np.ones(7, np.float32))
    policy = DiffusionPolicy(
        spec, NetworkConfig(19, 7, 4, hidden_dim=hidden_dim), norm, adaptor=AdaptorConfig(19, 7, 4, init_stride=2.0) if adaptor else None
    )
    if policy.adaptor is not None:
        with torch.no_grad():
            policy.adaptor.head.weight.normal_(0.0, 2.0)
    return policy


def make_checkpoint(path: Path, adaptor: bool = True, seed: int = 0) -> Path:
    return save_checkpoint(make_policy(adaptor, seed=seed), path, provenance={"note": "test policy with random weights"})


def log_column(path: Path, column: str, kind: type = int) -> list:
    """One column of a training run's log.csv, read with the csv module, each value cast by ``kind``."""
    with path.open(newline="") as f:
        return [kind(row[column]) for row in csv.DictReader(f)]


def last_logged(path: Path) -> int:
    """The last iteration a run's log.csv holds; -1 while it has no row (or does not exist yet)."""
    rows = log_column(path, "iteration") if path.exists() else []
    return rows[-1] if rows else -1


def wait_for(condition: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
    """Poll ``condition`` until it holds; fail the test (not hang it) after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.005)


def metric(url: str, name: str, **labels) -> float:
    """The sum of a Prometheus sample ``name`` over the series matching ``labels``, from /metrics."""
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    total = 0.0
    for fam in text_string_to_metric_families(httpx.get(url + "/metrics").text):
        for smp in fam.samples:
            if smp.name == name and all(smp.labels.get(k) == v for k, v in labels.items()):
                total += smp.value
    return total


def self_signed_cert(directory: Path) -> tuple[Path, Path]:
    """(key, certificate) PEM files for ``localhost`` and 127.0.0.1, valid for a day."""
    key, cert = directory / "key.pem", directory / "cert.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1",
         "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True,
    )  # fmt: skip
    return key, cert


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a robosuite quaternion observation (x, y, z, w)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_obs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {k: rng.uniform(-1, 1, size=SHAPES[k]).astype(np.float32) for k in KEYS}


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


class ServerThread:
    """A real d3p server (gRPC + HTTP on free loopback ports) on its own event loop thread."""

    def __init__(self, **settings):
        from d3p_server.launch import start_server
        from d3p_server.settings import ServerSettings

        settings = {"grpc_port": 0, "http_port": 0, **settings}
        self.settings = ServerSettings(host="127.0.0.1", **settings)
        self.loop = uvloop.new_event_loop()  # the loop d3p-server runs on
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server = asyncio.run_coroutine_threadsafe(start_server(self.settings), self.loop).result(timeout=60)

    @property
    def grpc_url(self) -> str:
        return f"grpc://127.0.0.1:{self.server.grpc_port}"

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.server.http_port}"

    def inspect(self):
        """What the engine holds (``wire.ipc.State``: rows, runner state per policy, paused)."""
        state = asyncio.run_coroutine_threadsafe(self.server.engine.inspect(), self.loop).result(timeout=10)
        assert state is not None, "the engine process did not answer Inspect"
        return state

    def drain(self) -> asyncio.Future:
        return asyncio.run_coroutine_threadsafe(self.server.drain_and_stop(), self.loop)

    def stop(self) -> None:
        self.drain().result(timeout=60)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)


@pytest.fixture(scope="module")
def server(tiny_checkpoint: Path) -> Iterator[ServerThread]:
    s = ServerThread(policies=[f"tiny={tiny_checkpoint}"], max_batch_size=16, max_inflight=64)
    yield s
    s.stop()
