"""The thin client on a robot's computer: installed alone (d3p-proto and d3p-client, no torch) with
numpy 2 and the newest grpcio, protobuf and httpx its ranges allow, it drives this server over
both transports. The test environment itself runs numpy 1.26 (robosuite's), so this builds a
separate virtual environment."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ServerThread

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = """
import sys, numpy as np
from d3p_client import PolicyClient
assert np.__version__.startswith("2."), np.__version__
for url in sys.argv[1:]:
    with PolicyClient(url) as c:
        info = c.info()
        obs = {s.name: np.zeros(s.shape, np.float32) for s in info.observation}
        r = c.act(obs, mode="fixed", steps=2, seed=0)
        assert r.actions.shape == (4, 7) and r.actions.dtype == np.float32 and r.nfe == 2, r
        with c.stream() as s:
            assert s.act({k: v.astype(np.float64) for k, v in obs.items()}, mode="fixed", steps=3).nfe == 3
print("ok", np.__version__)
"""


@pytest.mark.slow
def test_client_alone_with_numpy_2(server: ServerThread, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    install = [
        str(py),
        "-m",
        "pip",
        "install",
        "--quiet",
        "--disable-pip-version-check",
        "numpy>=2,<3",
        str(ROOT / "proto"),
        str(ROOT / "client"),
    ]
    subprocess.run(install, check=True, timeout=600)
    r = subprocess.run([str(py), "-c", SCRIPT, server.grpc_url, server.http_url], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("ok 2."), r.stdout + r.stderr
