"""Every command-line mistake is one line on stderr naming the problem, and exit status 2."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from d3p_loadtest.run import main as loadtest_main
from d3p_server.cli import main as server_main
from d3p_training.cli import main as train_main


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _one_line_error(capsys: pytest.CaptureFixture, code: int, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.fixture()
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for k in list(os.environ):
        if k.startswith("D3P_"):
            monkeypatch.delenv(k)
    return monkeypatch


def test_server_flags(tiny_checkpoint: Path, tmp_path: Path, capsys, clean_env) -> None:
    ok = ["--policy", f"tiny={tiny_checkpoint}"]
    cert = tmp_path / "cert.pem"
    cert.write_text("not really a certificate")
    cases = [
        (["--policy", "x=/nonexistent"], ("policy x", "/nonexistent", "does not exist")),
        ([*ok, "--max-batch-size", "0"], ("max_batch_size", "--max-batch-size", "greater than or equal to 1")),
        ([*ok, "--log-level", "verbose"], ("log_level", "verbose")),
        ([*ok, "--device", "cuda:99"], ("cuda:99", "not available")),
        ([*ok, "--device", "tpu"], ("tpu",)),
        ([*ok, "--tls-cert", str(cert)], ("tls_cert is set but tls_key is not",)),
        ([*ok, "--tls-key", str(tmp_path / "missing.pem"), "--tls-cert", str(cert)], ("tls_key", "not a readable file")),
        ([*ok, "--policy", "nameless"], ("NAME=CHECKPOINT_DIR",)),
        ([*ok, "--obs-bound", "-1"], ("obs_bound", "greater than 0")),
    ]
    for argv, words in cases:
        _one_line_error(capsys, server_main(argv), *words)


def test_server_environment(tiny_checkpoint: Path, capsys, clean_env) -> None:
    clean_env.setenv("D3P_GRPC_PORT", "abc")
    _one_line_error(capsys, server_main(["--policy", f"tiny={tiny_checkpoint}"]), "grpc_port", "D3P_GRPC_PORT", "'abc'")


def test_train_evaluate(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    from conftest import make_checkpoint

    no_adaptor = make_checkpoint(tmp_path / "plain", adaptor=False)
    base = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "out")]
    _one_line_error(capsys, train_main([*base, "--sampler", "bogus"]), "'bogus'", "fixed:K")
    _one_line_error(capsys, train_main([*base, "--sampler", "fixed:11"]), "fixed:11", "1..10")
    _one_line_error(capsys, train_main([*base, "--sampler", "fixed:0"]), "fixed:0")
    _one_line_error(capsys, train_main(["evaluate", "--checkpoint", str(no_adaptor), "--sampler", "d3p"]), "adaptor")
    _one_line_error(capsys, train_main(["evaluate", "--checkpoint", str(tmp_path / "nope")]), "does not exist")
    _one_line_error(capsys, train_main([*base, "--device", "cuda:99"]), "cuda:99")
    _one_line_error(capsys, train_main(["trace", "--checkpoint", str(no_adaptor), "--out", str(tmp_path / "t")]), "adaptor")
    assert not (tmp_path / "out").exists()  # refused before any worker or file
    # A folder holding another checkpoint's episodes is not finished with this one (they would mix).
    other = tmp_path / "other-eval"
    other.mkdir()
    (other / "episodes-fixed10.jsonl").write_text('{"seed": 100000}\n')
    sha = json.loads((no_adaptor / "manifest.json").read_text())["weights"]["sha256"]
    (other / "summary.json").write_text(json.dumps({"checkpoint": str(no_adaptor), "checkpoint_sha256": sha}))
    _one_line_error(capsys, train_main([*base[:3], "--out", str(other)]), str(no_adaptor), "another --out")
    # The same for a folder an interrupted evaluation left (source.json, no summary yet), and for another horizon.
    (other / "summary.json").unlink()
    (other / "source.json").write_text(json.dumps({"checkpoint": str(no_adaptor), "checkpoint_sha256": sha, "horizon": None}))
    _one_line_error(capsys, train_main([*base[:3], "--out", str(other)]), str(no_adaptor), "another --out")
    _one_line_error(capsys, train_main(["evaluate", "--checkpoint", str(no_adaptor), "--out", str(other), "--horizon", "8"]), "horizon")
    assert (other / "episodes-fixed10.jsonl").read_text() == '{"seed": 100000}\n'  # nothing lost


def test_train_bc_and_rl(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    missing = tmp_path / "none.hdf5"
    collect = ["collect", "--task", "square", "--num-demos", "1", "--out", str(tmp_path / "d.hdf5")]
    _one_line_error(capsys, train_main([*collect, "--fault-rate", "1.5"]), "--fault-rate", "[0, 1]", "1.5")
    _one_line_error(capsys, train_main([*collect, "--turn-fault-rate", "-0.1"]), "--turn-fault-rate", "-0.1")
    _one_line_error(capsys, train_main([*collect, "--action-noise", "-1"]), "--action-noise", ">= 0")
    _one_line_error(capsys, train_main([*collect, "--style", "teleop"]), "--style", "teleop")
    _one_line_error(capsys, train_main([*collect[:2], "gate", *collect[3:], "--style", "human"]), "--style human", "gate")
    assert not (tmp_path / "d.hdf5").exists()
    _one_line_error(
        capsys, train_main(["bc", "--task", "lift", "--dataset", str(missing), "--out", str(tmp_path / "b")]), "dataset", "does not exist"
    )
    rl = ["rl", "--task", "lift", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "r")]
    _one_line_error(capsys, train_main([*rl, "--set", "beta=abc"]), "--beta", "'abc'")
    _one_line_error(capsys, train_main([*rl, "--beta", "abc"]), "--beta", "'abc'")
    _one_line_error(capsys, train_main([*rl, "--set", "update_epochs=2.5"]), "--update-epochs", "'2.5'")
    _one_line_error(capsys, train_main([*rl, "--set", "bootstrap_at_horizon=1"]), "bootstrap_at_horizon takes true or false")
    _one_line_error(capsys, train_main([*rl, "--set", 'critic_hidden=[64, "x"]']), "--critic-hidden", "'x'")
    _one_line_error(capsys, train_main([*rl, "--set", "nonsense=1"]), "FIELD=VALUE")
    _one_line_error(capsys, train_main([*rl, "--nonsense", "1"]), "--nonsense")
    _one_line_error(capsys, train_main([*rl, "--set", "update_epochs=0"]), "update_epochs must be >= 1")
    _one_line_error(capsys, train_main([*rl, "--mode", "fast"]), "--mode", "fast")
    _one_line_error(capsys, train_main([*rl[:4], str(tmp_path / "missing"), *rl[5:]]), "does not exist")
    weights = (tiny_checkpoint / "model.safetensors").read_bytes()  # a checkpoint as --out: refused, not overwritten
    _one_line_error(capsys, train_main([*rl[:6], str(tiny_checkpoint)]), str(tiny_checkpoint), "no resume state", "new --out")
    assert (tiny_checkpoint / "model.safetensors").read_bytes() == weights
    _one_line_error(capsys, train_main(["rl", *rl[3:]]), "--task is required")
    _one_line_error(capsys, train_main(["rl", "--task", "kitchen", *rl[3:]]), "kitchen", "lift, can, square")
    _one_line_error(
        capsys, train_main([*rl, "--ray-address", "auto", "--env-backend", "processes"]), "--ray-address needs --env-backend ray"
    )
    _one_line_error(capsys, train_main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--episodes", "x"]), "--episodes", "'x'")
    _one_line_error(capsys, train_main(["evaluate", "--episodes", "3"]), "--checkpoint", "required")
    _one_line_error(capsys, train_main(["bogus"]), "unknown command 'bogus'", "collect")
    _one_line_error(capsys, train_main([]), "no command")
    assert not (tmp_path / "r").exists()


def test_typed_set_values_are_parsed(tiny_checkpoint: Path) -> None:
    """``--set FIELD=VALUE`` (JSON values) and the field's own flag reach the same RLConfig."""
    from d3p_training.cli import parse

    base = ["rl", "--task", "lift", "--checkpoint", str(tiny_checkpoint), "--out", "o"]
    legacy = ["beta=0.5", "update_epochs=3", "critic_hidden=[32, 32]", "stage1_max_iterations=null", "bootstrap_at_horizon=true"]
    cfg = parse([*base, *(a for kv in legacy for a in ("--set", kv)), "--set=adaptor_lr=1"]).config
    assert cfg.beta == 0.5 and cfg.update_epochs == 3 and cfg.critic_hidden == (32, 32)
    assert cfg.stage1_max_iterations is None and cfg.bootstrap_at_horizon is True and cfg.adaptor_lr == 1
    flags = ["--beta", "0.5", "--update-epochs", "3", "--critic-hidden", "32", "32", "--stage1-max-iterations", "None",
             "--bootstrap-at-horizon", "--adaptor-lr", "1"]  # fmt: skip
    assert parse([*base, *flags]).config == cfg
    untouched = parse(base).config
    assert untouched.zeta1 == 187.0 and untouched.bootstrap_at_horizon is False  # the lift preset, then the flags
    assert parse([*base, "--set", "bootstrap_at_horizon=false", "--no-reward-scale-running"]).config.reward_scale_running is False


def test_loadtest(capsys, tmp_path: Path) -> None:
    _one_line_error(capsys, loadtest_main(["closed", "--url", "foo://127.0.0.1:1", "--duration", "1"]), "foo://")
    down = f"grpc://127.0.0.1:{_free_port()}"
    _one_line_error(capsys, loadtest_main(["closed", "--url", down, "--duration", "1", "--timeout", "1"]), down)
    _one_line_error(
        capsys, loadtest_main(["open", "--url", f"http://127.0.0.1:{_free_port()}", "--rate", "5", "--timeout", "1"]), "127.0.0.1"
    )
    _one_line_error(capsys, loadtest_main(["closed", "--url", down, "--observations", str(tmp_path / "x.npz")]), "x.npz")


def test_console_scripts_print_one_line(tmp_path: Path) -> None:
    """The installed entry points, as a user runs them (no in-process shortcuts)."""
    bindir = Path(sys.executable).parent
    for argv, word in (
        ([str(bindir / "d3p-server"), "--policy", "x=/nonexistent"], "/nonexistent"),
        ([str(bindir / "d3p-train"), "evaluate", "--checkpoint", str(tmp_path), "--sampler", "bogus"], "manifest.json"),
    ):
        r = subprocess.run(
            argv, capture_output=True, text=True, timeout=120, env={k: v for k, v in os.environ.items() if not k.startswith("D3P_")}
        )
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and word in r.stderr, r.stderr
