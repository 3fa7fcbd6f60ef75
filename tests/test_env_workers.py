"""Environment workers for RL rollouts: processes and Ray actors, a worker killed mid-rollout, a
rollout redone by the trainer, and the same training command on a two-node Ray cluster."""

from __future__ import annotations

import csv
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import log_column, make_checkpoint

from d3p_policy import read_manifest

BIN = Path(sys.executable).parent


def _backend(name: str, n_envs: int = 2, workers: int = 2, address: str | None = None):
    from d3p_training.rl.ray_envs import RayVecEnv
    from d3p_training.rl.vecenv import VecEnv

    return VecEnv("lift", n_envs, workers) if name == "processes" else RayVecEnv("lift", n_envs, workers, address=address)


def _kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        if Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1].startswith("Z"):
            return  # a zombie: dead, not yet reaped by its parent
        time.sleep(0.05)
    raise AssertionError(f"process {pid} still alive")


def _chunk(n_envs: int) -> np.ndarray:
    return np.zeros((n_envs, 4, 7))


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["processes", "ray"])
def test_a_killed_env_worker_is_reported_and_replaced(backend: str) -> None:
    from d3p_training.rl.vecenv import EnvWorkerLost

    with _backend(backend) as vec:
        obs = vec.reset(np.array([1, 2]))
        assert obs.shape == (2, 19)
        o, r, s = vec.step(_chunk(2))
        assert o.shape == (2, 19) and r.shape == (2,) and s.shape == (2,)
        before = vec.pids()
        _kill(before[0])
        with pytest.raises(EnvWorkerLost, match="died"):
            vec.step(_chunk(2))  # never a hang, never a partial answer
        vec.restart()
        after = vec.pids()
        assert len(after) == 2 and not set(after) & set(before)
        again = vec.reset(np.array([1, 2]))
        # The same seeds give the same initial placement; physics without a hard reset is not
        # bit-exact, so the settled object may differ by a millimetre or two.
        np.testing.assert_allclose(again, obs, atol=5e-3)
        assert vec.step(_chunk(2))[0].shape == (2, 19)


def test_an_env_worker_whose_parent_is_gone_exits_cleanly() -> None:
    """A worker answering a parent that has died (here: closed its end of the pipe) stops with exit
    code 0, not a BrokenPipeError traceback per worker on the terminal of a killed run."""
    import multiprocessing as mp

    from d3p_training.rl.vecenv import _worker

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    p = ctx.Process(target=_worker, args=(child, "lift", 1), daemon=True)
    p.start()
    child.close()
    assert parent.poll(120) and parent.recv() == ("ok", None)
    parent.send(("reset", np.array([1])))
    parent.close()  # gone before the answer: the worker's send meets a closed pipe
    p.join(60)
    assert p.exitcode == 0


@pytest.mark.slow
@pytest.mark.parametrize("evaluate", [False, True])
def test_the_trainer_redoes_a_rollout_whose_worker_died(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, evaluate: bool) -> None:
    """A worker killed mid-rollout (or mid-evaluation, which comes first in an iteration that has
    one): that rollout or evaluation is run again from its start with fresh workers, and each
    iteration is logged once."""
    from d3p_training.rl import vecenv
    from d3p_training.rl.config import preset
    from d3p_training.rl.trainer import Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    cfg = preset("lift", iterations=2, n_envs=2, episodes_per_iteration=1, env_workers=2, horizon=12, critic_warmup_iterations=1, zeta1=-1.0,
                 batch_size=64, adaptor_batch_size=64, batch_reference_chunk_steps=None, threads=1,
                 eval_every=1 if evaluate else None, eval_episodes_per_env=1)  # fmt: skip
    calls = {"n": 0}
    step = vecenv.VecEnv.step

    def step_and_kill_once(self, chunks):
        calls["n"] += 1
        if calls["n"] == 2:  # the second chunk step of the first iteration
            _kill(self.pids()[1])
        return step(self, chunks)

    monkeypatch.setattr(vecenv.VecEnv, "step", step_and_kill_once)
    result = Trainer(cfg, base, tmp_path / "out").run()
    assert result["rollouts_redone"] == 1 and result["iterations"] == 2
    iters = log_column(tmp_path / "out" / "log.csv", "iteration")
    assert iters == [0, 1]
    # 3 chunk steps per 12-step episode: 2 until the loss, the redo, then the rest of the iterations
    if evaluate:  # the loss hits iteration 0's evaluation; each iteration then evaluates and rolls out
        assert calls["n"] == 2 + 3 + 3 + 3 + 3
        assert all(r["eval_success_rate"] != "" for r in csv.DictReader((tmp_path / "out" / "log.csv").open(newline="")))
    else:
        assert calls["n"] == 2 + 3 + 3


CLUSTER_CHECK = """
import sys
import numpy as np
from test_env_workers import _chunk, _kill
from d3p_training.rl.ray_envs import RayVecEnv
from d3p_training.rl.vecenv import EnvWorkerLost

with RayVecEnv("lift", 2, 2, address=sys.argv[1]) as vec:
    assert len({node for node, _ in vec.where()}) == 2, vec.where()  # one actor on each node
    vec.reset(np.array([3, 4]))
    _kill(vec.pids()[0])
    try:
        vec.step(_chunk(2))
        raise SystemExit("no EnvWorkerLost after a worker was killed")
    except EnvWorkerLost:
        pass
    vec.restart()
    assert len({node for node, _ in vec.where()}) == 2, vec.where()
    vec.reset(np.array([3, 4]))
    assert vec.step(_chunk(2))[0].shape == (2, 19)
print("cluster ok")
"""


@pytest.fixture
def two_node_cluster() -> Iterator[tuple[str, dict[str, str]]]:
    """A real Ray cluster on loopback: a head and a second node, one CPU each, token-authenticated.
    Yields its address and the environment its clients need (each runs in a process of its own:
    a process keeps the Ray authentication it first used)."""
    if shutil.which("ray", path=str(BIN)) is None:
        pytest.fail("the ray command is not installed with the training package")
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    port = 6390 + os.getpid() % 500
    ray = str(BIN / "ray")
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats"]
    try:
        subprocess.run([ray, "start", "--head", "--port", str(port), "--include-dashboard", "false", *common],
                       env=env, check=True, capture_output=True, timeout=120)  # fmt: skip
        subprocess.run([ray, "start", "--address", f"127.0.0.1:{port}", *common], env=env, check=True, capture_output=True, timeout=120)
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([ray, "stop", "--force"], env=env, capture_output=True, timeout=120)


@pytest.mark.slow
def test_rollouts_on_a_two_node_ray_cluster(two_node_cluster: tuple[str, dict[str, str]], tmp_path: Path) -> None:
    address, env = two_node_cluster
    done = subprocess.run([sys.executable, "-c", CLUSTER_CHECK, address], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "cluster ok" in done.stdout, done.stderr[-3000:]

    # The training command, pointed at the cluster: one iteration end to end.
    base = make_checkpoint(tmp_path / "base", adaptor=False)
    out = tmp_path / "rl"
    cmd = [sys.executable, "-m", "d3p_training.cli", "rl", "--task", "lift", "--checkpoint", str(base), "--out", str(out),
           "--iterations", "1", "--n-envs", "2", "--env-workers", "2", "--horizon", "8", "--ray-address", address,
           "--set", "batch_size=64", "--set", "adaptor_batch_size=64", "--set", "batch_reference_chunk_steps=null", "--set", "threads=1"]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert read_manifest(out)["provenance"]["iterations"] == 1


def test_ray_address_needs_the_ray_backend(tmp_path: Path) -> None:
    from d3p_training.cli import main

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    code = main(["rl", "--task", "lift", "--checkpoint", str(base), "--out", str(tmp_path / "o"), "--env-backend", "processes",
                 "--ray-address", "127.0.0.1:1"])  # fmt: skip
    assert code == 2
