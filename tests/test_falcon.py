"""Falcon streaming (d3p_policy.falcon): the sampler string, a threshold that admits nothing (the
fixed 10-step chain plus the selection's evaluation), one that admits everything (the lowest level
is reused, its chain continues from the buffered chunk), and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_policy

from d3p_policy import check_sampler, parse_sampler
from d3p_policy.consistency import student_from_teacher
from d3p_policy.falcon import FalconConfig, FalconStream
from d3p_policy.sampling import denoise_once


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
