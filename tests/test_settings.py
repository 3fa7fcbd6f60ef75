"""Server configuration from D3P_* environment variables and flags."""

from __future__ import annotations

from pathlib import Path

import pytest

from d3p_server.cli import parse_args
from d3p_server.settings import ServerSettings


def test_env_policies_are_comma_separated(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("D3P_POLICIES", "a=/ckpt/a,b=/ckpt/b")
    monkeypatch.setenv("D3P_MAX_BATCH_SIZE", "7")
    s = ServerSettings()
    assert s.policy_map() == {"a": Path("/ckpt/a"), "b": Path("/ckpt/b")}
    assert s.max_batch_size == 7


def test_flags_override_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("D3P_GRPC_PORT", "1234")
    s = parse_args(["--grpc-port", "4321", "--policy", "x=/c/x", "--token", "t"])
    assert s.grpc_port == 4321 and s.policy_map() == {"x": Path("/c/x")} and s.token == "t"


def test_bad_values_are_refused() -> None:
    with pytest.raises(ValueError, match="NAME=CHECKPOINT_DIR"):
        ServerSettings(policies=["nodir"]).policy_map()
    with pytest.raises(ValueError, match="given twice"):
        ServerSettings(policies=["a=/x", "a=/y"]).policy_map()
    with pytest.raises(ValueError):
        ServerSettings(max_batch_size=0)


def test_bundled_policies_exist() -> None:
    for name, path in ServerSettings().policy_map().items():
        assert (path / "manifest.json").is_file(), f"bundled policy {name} missing at {path}"
