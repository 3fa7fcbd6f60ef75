"""The per-row DDIM step, the samplers built on it, and the adaptor's level update."""

from __future__ import annotations

import math

import pytest
import torch

from d3p_policy import (
    Adaptor,
    AdaptorConfig,
    AdaptorStrides,
    DiffusionMLP,
    FixedSteps,
    NetworkConfig,
    NoiseSchedule,
    bound_next_level,
    ddim_step,
    ddim_transition,
    gaussian_log_prob,
    next_level,
    sample_chain,
)
from d3p_policy.sampling import initial_noise

TP, DA, OBS = 4, 7, 19


@pytest.fixture(scope="module")
def model() -> DiffusionMLP:
    torch.manual_seed(0)
    return DiffusionMLP(NetworkConfig(OBS, DA, TP, hidden_dim=64)).eval()


@pytest.fixture(scope="module")
def schedule() -> NoiseSchedule:
    return NoiseSchedule()


def test_levels_follow_dppo_grid(schedule: NoiseSchedule) -> None:
    t = schedule.level_timesteps()
    assert t[1].item() == 0 and t[10].item() == 90  # top level is t = 90, not T - 1
    ab = schedule.level_alpha_bars()
    assert ab[0].item() == 1.0
    assert torch.all(ab[1:] < ab[:-1])  # noisier with every level
    assert schedule.fixed_levels(10) == list(range(10, -1, -1))
    assert schedule.fixed_levels(1) == [10, 0]
    assert schedule.fixed_levels(3) == [10, 7, 3, 0]
    with pytest.raises(ValueError, match="1..10"):
        schedule.fixed_levels(11)


def test_mixed_batch_step_equals_rows_one_by_one(schedule: NoiseSchedule) -> None:
    g = torch.Generator().manual_seed(1)
    b = 6
    x = torch.randn(b, TP, DA, generator=g)
    eps = torch.randn(b, TP, DA, generator=g)
    noise = torch.randn(b, TP, DA, generator=g)
    i = torch.tensor([10, 9, 7, 5, 2, 1])
    j = torch.tensor([0, 8, 3, 4, 0, 0])
    eta = torch.tensor([0.0, 1.0, 1.0, 0.0, 1.0, 0.0])
    ab = schedule.level_alpha_bars()
    batched = ddim_step(x, eps, i, j, ab, eta=eta, std_min=0.1, noise=noise)
    for r in range(b):
        single = ddim_step(
            x[r : r + 1], eps[r : r + 1], i[r : r + 1], j[r : r + 1], ab, eta=eta[r : r + 1], std_min=0.1, noise=noise[r : r + 1]
        )
        torch.testing.assert_close(batched.x_next[r : r + 1], single.x_next, rtol=0, atol=1e-6)
        torch.testing.assert_close(batched.std[r : r + 1], single.std, rtol=0, atol=0)


def test_eta_zero_is_deterministic(schedule: NoiseSchedule) -> None:
    x = torch.randn(3, TP, DA)
    eps = torch.randn(3, TP, DA)
    i, j = torch.tensor([10, 6, 3]), torch.tensor([5, 2, 0])
    ab = schedule.level_alpha_bars()
    a = ddim_step(x, eps, i, j, ab, eta=0.0, std_min=0.1, generator=torch.Generator().manual_seed(1))
    b = ddim_step(x, eps, i, j, ab, eta=0.0, std_min=0.1, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a.x_next, b.x_next)
    assert torch.equal(a.std, torch.zeros(3))


def test_eta_one_matches_ddpm_posterior_variance(schedule: NoiseSchedule) -> None:
    # With η = 1 the DDIM σ² is the DDPM posterior variance (1−ᾱ_j)/(1−ᾱ_i)·(1−ᾱ_i/ᾱ_j).
    ab = schedule.level_alpha_bars()
    i, j = 7, 4
    _, std, _ = ddim_transition(torch.zeros(1, TP, DA), torch.zeros(1, TP, DA), ab[[i]], ab[[j]], torch.ones(1))
    expected = (1 - ab[j]) / (1 - ab[i]) * (1 - ab[i] / ab[j])
    assert math.isclose(std.item() ** 2, expected.item(), rel_tol=1e-5)


def test_std_floor_and_log_prob(schedule: NoiseSchedule) -> None:
    ab = schedule.level_alpha_bars()
    x, eps = torch.randn(2, TP, DA), torch.randn(2, TP, DA)
    # Last step (to level 0) has σ = 0; the RL floor makes it 0.1.
    res = ddim_step(
        x, eps, torch.tensor([1, 1]), torch.tensor([0, 0]), ab, eta=1.0, std_min=0.1, generator=torch.Generator().manual_seed(0)
    )
    assert torch.allclose(res.std, torch.full((2,), 0.1))
    lp = gaussian_log_prob(res.x_next, res.mean, res.std)
    manual = torch.distributions.Normal(res.mean, 0.1).log_prob(res.x_next).flatten(1).sum(1)
    torch.testing.assert_close(lp, manual)


def test_step_rejects_non_decreasing_levels(schedule: NoiseSchedule) -> None:
    x = torch.zeros(1, TP, DA)
    with pytest.raises(ValueError, match="lower level"):
        ddim_step(x, x, torch.tensor([3]), torch.tensor([3]), schedule.level_alpha_bars())


def test_fixed_ten_through_adaptor_path_equals_fixed_ten(model: DiffusionMLP, schedule: NoiseSchedule) -> None:
    obs = torch.randn(5, OBS)
    x0 = initial_noise(5, TP, DA, torch.Generator().manual_seed(3))
    direct = sample_chain(model, schedule, obs, FixedSteps(schedule, 10), x_init=x0.clone())
    adaptor = Adaptor(AdaptorConfig(OBS, DA, TP, init_stride=1.5))  # zero head weights: stride 1.5 everywhere
    via = sample_chain(model, schedule, obs, AdaptorStrides(adaptor), x_init=x0.clone())
    assert torch.equal(direct.actions, via.actions)
    assert direct.nfe.tolist() == via.nfe.tolist() == [10] * 5
    assert via.levels[0] == list(range(10, -1, -1))


def test_fixed_k_visits_k_levels(model: DiffusionMLP, schedule: NoiseSchedule) -> None:
    obs = torch.randn(2, OBS)
    for k in (1, 2, 3, 5, 10):
        res = sample_chain(model, schedule, obs, FixedSteps(schedule, k), generator=torch.Generator().manual_seed(0))
        assert res.nfe.tolist() == [k, k]
        assert res.levels[0] == schedule.fixed_levels(k)
        assert torch.all(res.actions.abs() <= 1.0 + 1e-6)


def test_rows_with_different_strides_progress_independently(model: DiffusionMLP, schedule: NoiseSchedule) -> None:
    class PerRow:
        def __call__(self, obs, x, level):  # row 0 stride 1, row 1 stride 5
            stride = torch.where(obs[:, 0] > 0, torch.ones_like(level), torch.full_like(level, 5))
            return torch.clamp(level - stride, min=0)

    obs = torch.zeros(2, OBS)
    obs[0, 0], obs[1, 0] = 1.0, -1.0
    res = sample_chain(model, schedule, obs, PerRow(), generator=torch.Generator().manual_seed(0))
    assert res.nfe.tolist() == [10, 2]
    assert res.levels[1] == [10, 5, 0]


@pytest.mark.parametrize("stride", [-3.0, 0.0, 0.5, 0.99, 1.0, 1.7, 2.0, 9.9, 25.0])
def test_next_level_always_progresses(stride: float) -> None:
    level = torch.arange(1, 11)
    j = next_level(level, torch.full((10,), stride))
    assert torch.all(j < level)
    assert torch.all(j >= 0)
    expected = torch.clamp(level - max(math.floor(stride), 1), min=0)
    assert torch.equal(j, expected)


def test_adaptor_is_small_relative_to_base() -> None:
    base = DiffusionMLP(NetworkConfig(23, 7, 4, hidden_dim=512))
    adaptor = Adaptor(AdaptorConfig(23, 7, 4))
    n_base = sum(p.numel() for p in base.parameters())
    n_adaptor = sum(p.numel() for p in adaptor.parameters())
    assert n_adaptor * 15 < n_base


def test_nfe_bounds(model: DiffusionMLP, schedule: NoiseSchedule) -> None:
    obs = torch.randn(1, OBS)
    capped = sample_chain(model, schedule, obs, FixedSteps(schedule, 10), generator=torch.Generator().manual_seed(0), max_nfe=3)
    assert capped.nfe.tolist() == [3] and capped.levels[0] == [10, 9, 8, 0]
    floored = sample_chain(model, schedule, obs, FixedSteps(schedule, 1), generator=torch.Generator().manual_seed(0), min_nfe=4)
    assert floored.nfe.tolist() == [4] and floored.levels[0] == [10, 3, 2, 1, 0]
    both = sample_chain(model, schedule, obs, FixedSteps(schedule, 2), generator=torch.Generator().manual_seed(0), min_nfe=3, max_nfe=3)
    assert both.nfe.tolist() == [3]


def test_bound_next_level_per_row() -> None:
    level = torch.tensor([10, 10, 5, 2, 10])
    proposed = torch.tensor([9, 0, 0, 1, 0])
    done = torch.tensor([0, 0, 3, 1, 0])
    min_nfe = torch.tensor([0, 6, 0, 5, 0])
    max_nfe = torch.tensor([1, 0, 0, 0, 2])
    out = bound_next_level(level, proposed, done, min_nfe, max_nfe)
    # row 0: budget of 1 spent → 0; row 1: owes 5 more → 5; row 2: untouched; row 3: owes 3 but
    # only one level below the next → stride 1; row 4: budget not spent yet → proposal kept.
    assert out.tolist() == [0, 5, 0, 1, 0]


def test_fixed_steps_off_grid_goes_to_next_grid_level(schedule: NoiseSchedule) -> None:
    rule = FixedSteps(schedule, 3)  # grid 10, 7, 3, 0
    nxt = rule(torch.zeros(4, OBS), torch.zeros(4, TP, DA), torch.tensor([10, 8, 7, 4]))
    assert nxt.tolist() == [7, 7, 3, 3]
