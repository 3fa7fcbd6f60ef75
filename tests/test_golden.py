"""Golden outputs: every committed checkpoint still produces the action chunks it produced when
it was committed, for fixed observations and seeds (stored in tests/golden/checkpoints.safetensors
by scripts/tooling/golden.py). A change here means the math, the checkpoint format or the normaliser
changed what a trained policy does; regenerate only when a checkpoint is replaced on purpose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from d3p_policy import golden, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]

GOLDEN = load_file(str(ROOT / "tests" / "golden" / "checkpoints.safetensors"))
NAMES = sorted({k.split("/")[0] for k in GOLDEN})
# Float noise between CPUs: the same checkpoints give chunks up to 1.7e-5 apart on an x86 machine
# without AVX-512 (measured 2026-12-17, square-bc-300demos at fixed:1) from the ones pinned on
# another; a regression in the math, the format or the normaliser moves them by far more.
ATOL = 1e-4


def test_every_committed_checkpoint_is_pinned() -> None:
    assert NAMES == [d.name for d in golden.checkpoints(ROOT / "checkpoints")]


@pytest.mark.parametrize("name", NAMES)
def test_checkpoint_reproduces_its_golden_chunks(name: str) -> None:
    policy = load_checkpoint(ROOT / "checkpoints" / name)
    obs = GOLDEN[f"{name}/obs"]
    np.testing.assert_array_equal(obs, golden.golden_observations(policy))
    samplers = golden.samplers_of(policy)
    pinned = sorted({k.split("/")[1] for k in GOLDEN if k.startswith(f"{name}/") and k.endswith("/actions")})
    assert pinned == sorted(samplers), f"{name} is pinned under {pinned}, expected {list(samplers)}"
    for sampler in samplers:
        actions, nfe = golden.chunks(policy, obs, sampler)
        np.testing.assert_array_equal(nfe, GOLDEN[f"{name}/{sampler}/nfe"], err_msg=f"{name} {sampler}")
        np.testing.assert_allclose(actions, GOLDEN[f"{name}/{sampler}/actions"], rtol=0, atol=ATOL, err_msg=f"{name} {sampler}")


@pytest.mark.parametrize("engine", ["process", "inprocess"])
def test_the_bundled_policies_serve_their_golden_chunks(engine: str) -> None:
    """Every policy `make serve` loads, through the server and client, as a robot gets them, in
    both engine layouts."""
    from conftest import ServerThread

    from d3p_client import PolicyClient
    from d3p_server.settings import ServerSettings

    bundled = ServerSettings().policy_map()
    assert {"lift", "square"} <= set(bundled)
    s = ServerThread(policies=[f"{name}={path}" for name, path in bundled.items()], engine=engine)
    try:
        with PolicyClient(s.grpc_url) as c:
            for name, path in bundled.items():
                key = path.name  # golden outputs are stored per checkpoint folder
                spec = c.info(name)
                obs = GOLDEN[f"{key}/obs"]
                sizes = np.cumsum([0, *[int(np.prod(t.shape)) for t in spec.observation]])
                samplers = [("d3p", "d3p", 0)] if spec.has_adaptor else []
                for i, row in enumerate(obs):
                    o = {t.name: row[sizes[j] : sizes[j + 1]].reshape(t.shape) for j, t in enumerate(spec.observation)}
                    for sampler, mode, steps in (*samplers, ("fixed:3", "fixed", 3)):
                        served = c.act(o, policy=name, mode=mode, steps=steps, seed=golden.SEED + i)
                        want = GOLDEN[f"{key}/{sampler}/actions"][i]
                        np.testing.assert_allclose(served.actions, want, rtol=0, atol=ATOL, err_msg=f"{name} {sampler}")
                        assert served.nfe == GOLDEN[f"{key}/{sampler}/nfe"][i]
    finally:
        s.stop()
