"""The SDK's surface: one options type for every ``act``, and one status -> exception table that
agrees with the server's outcome table (the SDK imports no server code, so this test joins them)."""

from __future__ import annotations

import inspect

import grpc
import pytest
from conftest import ServerThread, random_obs

import d3p_client
from d3p_client import ActOptions, AsyncPolicyClient, AsyncStreamSession, PolicyClient, StreamSession
from d3p_client import types as sdk
from d3p_server.wire import errors


def test_the_sdk_table_covers_every_server_outcome() -> None:
    for status, outcome in errors.OUTCOMES.items():
        if status in ("ok", "internal", "cancelled"):  # a chunk; a server fault; nobody is left to read it
            assert status not in sdk.BY_STATUS
            continue
        assert status in sdk.BY_STATUS, status
        assert sdk.HTTP_STATUS[outcome.http] == status, status
        assert outcome.grpc.lower() == status or status == "unsupported_media_type", status  # 415 travels as INVALID_ARGUMENT over gRPC
    assert set(sdk.HTTP_STATUS.values()) == set(sdk.BY_STATUS)
    assert isinstance(sdk.error_for("internal", "boom", generic="INTERNAL: boom"), sdk.ServerError)
    err = sdk.error_for("resource_exhausted", "full", retry_after_s=0.05)
    assert isinstance(err, sdk.Overloaded) and err.retry_after_s == 0.05
    err = sdk.error_for("invalid_argument", "observation['x']: no", "observation['x']")
    assert isinstance(err, sdk.InvalidInput) and err.field == "observation['x']"
    for code in grpc.StatusCode:  # every gRPC code the table names exists
        if code.name.lower() in sdk.BY_STATUS:
            assert errors.OUTCOMES[code.name.lower()].grpc == code.name


def test_every_act_has_one_signature() -> None:
    for cls in (PolicyClient, StreamSession, AsyncPolicyClient, AsyncStreamSession):
        params = list(inspect.signature(cls.act).parameters)
        assert params == ["self", "obs", "options", "overrides"], (cls.__name__, params)
    assert "ActOptions" in d3p_client.__all__


def test_options_and_overrides(server: ServerThread) -> None:
    obs = random_obs(__import__("numpy").random.default_rng(3))
    fixed = ActOptions(mode="fixed", steps=3, seed=1)
    with PolicyClient(server.grpc_url) as c:
        a = c.act(obs, fixed)
        b = c.act(obs, mode="fixed", steps=3, seed=1)
        c5 = c.act(obs, fixed, steps=5)  # the name overrides the options
        assert a.nfe == b.nfe == 3 and c5.nfe == 5
        assert (a.actions == b.actions).all()
        with pytest.raises(TypeError, match="unexpected option 'stpes'"):
            c.act(obs, stpes=3)
        with c.stream() as s:
            assert s.act(obs, fixed).nfe == 3
    assert fixed.with_() is fixed and fixed.with_(steps=2) == ActOptions(mode="fixed", steps=2, seed=1)
