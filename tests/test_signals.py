"""SIGTERM to the server's whole process group, as systemd's ``KillMode=control-group``, a closing
terminal or ``kill -- -PGID`` deliver it: every process gets the signal at once. The engine ignores
it and stops when its frontends have drained, so every admitted request is answered and the server
exits 0, in each layout. (Before, the engine process died with the signal and every request in
flight failed with "the engine process exited".)"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import random_obs

from d3p_client import AsyncPolicyClient, RetryPolicy

REPO = Path(__file__).resolve().parent.parent
SQUARE = REPO / "checkpoints" / "square-d3p-t-s1"  # the 1024-wide network: a step takes long enough to catch rows in flight
REQUESTS = 48


def _inflight(http_port: int) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"http://127.0.0.1:{http_port}/metrics", timeout=5).text
    return sum(s.value for f in text_string_to_metric_families(text) for s in f.samples if s.name == "d3p_inflight_requests")


@pytest.mark.parametrize("layout", [["--engine", "process"], ["--engine", "inprocess"], ["--frontends", "2"]], ids=lambda a: a[1])
def test_sigterm_to_the_whole_group_answers_every_request_in_flight(layout: list[str]) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "d3p_server.cli", "--policy", f"square={SQUARE}", "--host", "127.0.0.1", "--grpc-port", "0",
         "--http-port", "0", "--max-batch-size", "1", *layout],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert "ready" in line, proc.stderr.read() if proc.stderr else line
        words = line.split()  # d3p-server ready: grpc :P  http :Q  ...
        grpc_port, http_port = int(words[3].lstrip(":")), int(words[5].lstrip(":"))
        obs = random_obs(np.random.default_rng(0))
        obs = {"object": np.zeros(14, np.float32), **{k: v for k, v in obs.items() if k != "object"}}  # Square's 23 values

        async def run() -> tuple[list, float]:
            async with AsyncPolicyClient(f"grpc://127.0.0.1:{grpc_port}", timeout=60, retry=RetryPolicy(attempts=1)) as c:
                await c.info()
                calls = [asyncio.ensure_future(c.act(obs, mode="fixed", steps=10, seed=i)) for i in range(REQUESTS)]
                held = 0.0
                for _ in range(400):  # until the engine holds at least 10 (the rows step one at a time)
                    held = await asyncio.to_thread(_inflight, http_port)
                    if held >= 10:
                        break
                    await asyncio.sleep(0.005)
                os.killpg(proc.pid, signal.SIGTERM)
                return await asyncio.gather(*calls, return_exceptions=True), held

        results, held = asyncio.run(run())
        assert held >= 10, f"only {held} rows in flight when the signal was sent"
        answered = [r for r in results if not isinstance(r, BaseException)]
        # Every admitted request is answered; a request that had not reached the server's service
        # when the drain began is refused as such (never as a lost engine), so a client retries it.
        refused = [f"{type(r).__name__}: {r}" for r in results if isinstance(r, BaseException)]
        assert set(refused) <= {"Unavailable: server is shutting down"}, refused[:3]
        assert len(answered) >= held and [r.nfe for r in answered] == [10] * len(answered)
        assert proc.wait(timeout=60) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
