"""Falcon streaming (d3p_policy.falcon): the sampler string, a threshold that admits nothing (the
fixed 10-step chain plus the selection's evaluation), one that admits everything (the lowest level
is reused, its chain continues from the buffered chunk), the refusals; served on a stream, the
same chunks as in process, and a stream's history bounded in time and by policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import KEYS, ServerThread, make_policy, random_obs

from d3p_client import InvalidInput, PolicyClient
from d3p_policy import check_sampler, load_checkpoint, parse_sampler, save_checkpoint
from d3p_policy.consistency import student_from_teacher
from d3p_policy.falcon import FalconConfig, FalconStream
from d3p_policy.sampling import denoise_once
from d3p_server.frontend.streams import FalconHistory
from d3p_server.wire.messages import ChunkResult


def observations(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, (1, 19)).astype(np.float32) for _ in range(n)]


def test_sampler_strings() -> None:
    assert FalconConfig.parse("falcon:0.05") == FalconConfig(0.05, 1.0)
    assert FalconConfig.parse("falcon:0.1:0.5") == FalconConfig(0.1, 0.5)
    assert FalconConfig.parse("falcon:0.1:0.5").name == "falcon:0.1:0.5" and FalconConfig(0.2).name == "falcon:0.2"
    assert parse_sampler("falcon:0.05") == ("falcon", 0)
    for bad, why in (("falcon", "falcon:EPS"), ("falcon:x", "numbers"), ("falcon:-1", "epsilon"), ("falcon:0.1:0", "kappa"),
                     ("falcon:nan", "epsilon"), ("falcon:1:2:3", "falcon:EPS")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            parse_sampler(bad)
    assert check_sampler("falcon:0.1", {"schedule": {"num_levels": 10}, "network": {}}) == ("falcon", 0)
    with pytest.raises(ValueError, match="consistency student"):
        check_sampler("falcon:0.1", {"schedule": {"num_levels": 10}, "network": {"consistency": True}})


def test_a_threshold_that_admits_nothing_is_the_full_chain_plus_the_selection() -> None:
    policy = make_policy(adaptor=False, seed=1)
    obs = observations(4)
    stream = policy.stream("falcon:0", torch.Generator().manual_seed(7))
    fixed = torch.Generator().manual_seed(7)
    for n, o in enumerate(obs):
        actions, chain = stream(o)
        want, _ = policy.sample(o, "fixed:10", generator=fixed)  # the same noise, drawn in the same order
        np.testing.assert_allclose(actions, want, rtol=0, atol=1e-6)
        assert int(chain.nfe[0]) == (10 if n == 0 else 11)  # from the second chunk on, the selection's evaluation counts
        assert chain.levels[0] == list(range(10, -1, -1))
    assert stream.falcon.reused == 0 and stream.falcon.candidates == 2 * 9  # two chains' levels 9..1


def test_a_threshold_that_admits_everything_reuses_the_lowest_level() -> None:
    policy = make_policy(adaptor=False, seed=2)
    obs = observations(6, seed=1)
    stream = policy.stream("falcon:1e9:0.001", torch.Generator().manual_seed(0))  # everything passes; κ → 0: the lowest level
    falcon: FalconStream = stream.falcon
    nfe = []
    for n, o in enumerate(obs):
        if n == 1:  # the chunk it will continue from: the first chain's level-1 chunk
            x1 = next(x for x, lv in falcon._chains[0] if lv == 1).clone()
        actions, chain = stream(o)
        nfe.append(int(chain.nfe[0]))
        if n == 1:
            assert chain.levels[0] == [1, 0]
            with torch.no_grad():
                on = policy.normalizer.normalize_obs(torch.as_tensor(o))
                tables = (policy.schedule.level_timesteps(), policy.schedule.level_alpha_bars())
                x0 = denoise_once(policy.model, tables, on, x1[None], torch.tensor([1]), torch.tensor([0]))
            np.testing.assert_allclose(actions, policy.normalizer.unnormalize_action(x0.clamp(-1, 1)).numpy(), rtol=0, atol=1e-6)
    # a chain from level 1 passes no level to buffer, so the buffer (two chains) empties every third
    # chunk; with nothing to select from there is no selection to count
    assert nfe == [10, 2, 2, 10, 2, 2]
    assert falcon.reused == 4


def test_falcon_refusals() -> None:
    policy = make_policy(adaptor=False)
    with pytest.raises(ValueError, match="DiffusionPolicy.stream"):
        policy.sample(observations(1)[0], "falcon:0.1")
    stream = policy.stream("falcon:0.1")
    with pytest.raises(ValueError, match=r"shape \(1, 19\)"):
        stream(np.zeros((2, 19), np.float32))
    with pytest.raises(ValueError, match="consistency student"):
        FalconStream(student_from_teacher(policy.model), policy.schedule, FalconConfig(0.1))


def test_a_served_falcon_stream_equals_in_process(tmp_path: Path) -> None:
    path = save_checkpoint(make_policy(adaptor=False, seed=3), tmp_path / "base")
    policy = load_checkpoint(path)
    server = ServerThread(policies=[f"base={path}"], max_batch_size=8)
    try:
        rng = np.random.default_rng(2)
        obs = [random_obs(rng) for _ in range(4)]
        options = {"mode": "falcon", "seed": 5, "falcon_epsilon": 1e9, "falcon_kappa": 0.001}
        local = policy.stream("falcon:1e9:0.001", torch.Generator().manual_seed(5))
        for url in (server.grpc_url, server.http_url):  # a unary call has no history to continue
            with PolicyClient(url) as client, pytest.raises(InvalidInput, match="StreamAct"):
                client.act(obs[0], **options)
        with PolicyClient(server.grpc_url) as client, client.stream() as session:
            served = [session.act(o, **options) for o in obs]
        for n, (o, r) in enumerate(zip(obs[:3], served)):  # the fourth starts afresh from noise (see below)
            want, chain = local(np.concatenate([o[k].ravel() for k in KEYS])[None])
            np.testing.assert_allclose(r.actions, want[0], rtol=0, atol=1e-5, err_msg=f"chunk {n}")
            assert r.nfe == int(chain.nfe[0]) and list(r.levels) == chain.levels[0] and r.mode == "falcon"
        assert [r.nfe for r in served] == [10, 2, 2, 10] and list(served[1].levels) == [1, 0]
        # a new stream has no history: its first chunk is the full chain again
        with PolicyClient(server.grpc_url) as client, client.stream() as session:
            assert session.act(obs[0], **options).nfe == 10
            with pytest.raises(InvalidInput, match="NFE bounds"):
                session.act(obs[0], **options, max_nfe=3)
        assert _raw_stream_nfe(server, obs[:2], flat=True) == _raw_stream_nfe(server, obs[:2], flat=False) == [10, 2]
    finally:
        server.stop()


def _raw_stream_nfe(server: ServerThread, obs: list, flat: bool) -> list[int]:
    """A StreamAct whose Falcon parameters travel as ``params.falcon`` or, as clients written
    before the oneof send them, as the flat fields 8 and 9: the server reads both."""
    import grpc

    from d3p.v1 import codec
    from d3p.v1 import policy_pb2 as pb
    from d3p.v1 import policy_pb2_grpc as pb_grpc

    def request(o: dict) -> pb.ActRequest:
        opts = pb.ActOptions(mode=pb.MODE_FALCON, seed=5)
        if flat:
            opts.falcon_epsilon, opts.falcon_kappa = 1e9, 0.001
        else:
            opts.falcon.epsilon, opts.falcon.kappa = 1e9, 0.001
        return pb.ActRequest(observation=[codec.encode(k, v) for k, v in o.items()], options=opts)

    with grpc.insecure_channel(f"127.0.0.1:{server.server.grpc_port}") as ch:
        answers = list(pb_grpc.PolicyServiceStub(ch).StreamAct(iter([request(o) for o in obs]), timeout=10))
    assert not any(a.HasField("error") for a in answers), [a.error for a in answers]
    return [a.nfe for a in answers]


def test_a_stream_history_is_bounded_in_time_and_by_policy() -> None:
    now = [0.0]
    h = FalconHistory(history=2, ttl_s=1.0, clock=lambda: now[0])
    assert h.prior("a", 0.1, 1.0).levels == [] and h.prior("a", 0.1, 1.0).reference == b""
    chunk = np.zeros((4, 7), np.float32).tobytes()

    def answer(levels: list[int]) -> ChunkResult:
        return ChunkResult(key="k", request_id="r", policy="a", mode="falcon", actions=chunk, shape=(4, 7), nfe=len(levels),
                           levels=[10, *levels], act_steps=4, trail_levels=levels, trail=chunk * len(levels))  # fmt: skip

    for levels in ([9, 8, 0], [3, 2, 1, 0], [1, 0]):
        h.record(answer(levels))
    prior = h.prior("a", 0.1, 1.0)
    assert prior.levels == [1, 3, 2, 1] and len(prior.candidates) == 4 * len(chunk) and prior.reference == chunk  # two chains, newest first
    now[0] = 1.5  # older than the TTL: forgotten
    assert h.prior("a", 0.1, 1.0).levels == []
    h.record(answer([2, 1, 0]))
    assert h.prior("b", 0.1, 1.0).levels == [] and h.prior("a", 0.1, 1.0).levels == []  # another policy's history is not used
