"""Consistency-policy distillation's math (d3p_policy.consistency): the pseudo-Huber distance against
hand values, a student that starts as its teacher, finite gradients at level 0, and a short
distillation that lowers both losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import make_policy

from d3p_policy.consistency import (
    ConsistencyMLP,
    Levels,
    cp_levels,
    cp_sample,
    ctm_loss,
    default_huber_c,
    dsm_loss,
    frozen_copy,
    jump,
    pseudo_huber,
    sample_levels,
)
from d3p_policy.diffusion import ddim_transition
from d3p_policy.sampling import FixedSteps, sample_chain


def test_pseudo_huber_hand_values() -> None:
    x = torch.tensor([[3.0, 4.0], [1.0, 1.0], [0.5, -0.5]])
    y = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    d = pseudo_huber(x, y, c=1.0)
    np.testing.assert_allclose(d.numpy(), [math.sqrt(26) - 1, 0.0, math.sqrt(1.5) - 1], rtol=1e-6)
    np.testing.assert_allclose(pseudo_huber(x, y, c=0.0).numpy(), [5.0, 0.0, math.sqrt(0.5)], rtol=1e-6)  # c = 0: the L2 norm
    # small c: about the L2 norm for large errors, about ‖·‖²/2c for small ones
    small = pseudo_huber(torch.tensor([[1e-4]]), torch.zeros(1, 1), c=0.01)
    assert small.item() == pytest.approx(1e-8 / 0.02, rel=1e-3)
    assert default_huber_c(28) == pytest.approx(0.00054 * math.sqrt(28))


@pytest.fixture()
def teacher_and_student():
    policy = make_policy(adaptor=False, seed=4)
    student = ConsistencyMLP.from_teacher(policy.model, policy.schedule.num_levels)
    return policy, student, Levels.of(policy.schedule)


def test_the_student_starts_as_the_teachers_ddim_jump(teacher_and_student) -> None:
    policy, student, levels = teacher_and_student
    g = torch.Generator().manual_seed(0)
    b = 64
    obs, x = torch.rand(b, 19, generator=g) * 2 - 1, torch.randn(b, 4, 7, generator=g)
    i = torch.randint(1, 11, (b,), generator=g)
    s = (torch.rand(b, generator=g) * i).long()
    with torch.no_grad():
        got = jump(student, levels, obs, x, i, s)
        eps = policy.model(x, levels.timesteps[i], obs)
        want, _, x0 = ddim_transition(x, eps, levels.alpha_bars[i], levels.alpha_bars[s], torch.zeros(b))
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(got[s == 0], x0[s == 0])  # a jump to level 0 is the clean-chunk estimate
    # and K jumps along the fixed grid are the teacher's fixed K-step chain, from the same noise
    for k in (1, 3, 10):
        assert cp_levels(10, k) == policy.schedule.fixed_levels(k)
        with torch.no_grad():
            chain = sample_chain(policy.model, policy.schedule, obs, FixedSteps(policy.schedule, k), x_init=x.clone())
            torch.testing.assert_close(cp_sample(student, levels, obs, x, k), chain.actions, atol=1e-5, rtol=1e-5)


def test_staying_at_a_level_is_the_identity_with_finite_gradients(teacher_and_student) -> None:
    _, student, levels = teacher_and_student
    x = torch.randn(3, 4, 7, requires_grad=True)
    i = torch.tensor([0, 4, 4])
    s = torch.tensor([0, 4, 1])
    out = jump(student, levels, torch.zeros(3, 19), x, i, s)
    torch.testing.assert_close(out[:2], x[:2])
    out.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in student.parameters())


def test_sampled_levels_are_in_range() -> None:
    i, s = sample_levels(10, 5000, torch.Generator().manual_seed(1))
    assert int(i.min()) == 1 and int(i.max()) == 10
    assert bool((s >= 0).all() and (s < i).all()) and int(s.max()) == 9


def test_a_short_distillation_lowers_both_losses(teacher_and_student) -> None:
    policy, student, levels = teacher_and_student
    g = torch.Generator().manual_seed(2)
    n = 256  # a fixed "dataset": chunks that depend on the observation
    obs = torch.rand(n, 19, generator=g) * 2 - 1
    x0 = torch.tanh(obs[:, :7, None].transpose(1, 2).expand(n, 4, 7) + 0.1 * torch.randn(n, 4, 7, generator=g))
    c = default_huber_c(28)
    fixed = torch.Generator().manual_seed(3)
    i_eval, s_eval = sample_levels(10, n, fixed)
    noise_eval = torch.randn(n, 4, 7, generator=fixed)

    def losses() -> tuple[float, float]:
        with torch.no_grad():
            target = frozen_copy(student)
            return (
                dsm_loss(student, levels, obs, x0, i_eval, noise_eval, c).item(),
                ctm_loss(student, target, policy.model, levels, obs, x0, i_eval, s_eval, noise_eval, c).item(),
            )

    before = losses()
    opt = torch.optim.AdamW(student.parameters(), lr=1e-3, weight_decay=1e-6)
    for _ in range(60):
        idx = torch.randint(0, n, (64,), generator=g)
        i, s = sample_levels(10, 64, g)
        noise = torch.randn(64, 4, 7, generator=g)
        target = frozen_copy(student)
        loss = dsm_loss(student, levels, obs[idx], x0[idx], i, noise, c) + ctm_loss(
            student, target, policy.model, levels, obs[idx], x0[idx], i, s, noise, c
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = losses()
    assert after[0] < 0.85 * before[0], (before, after)
    assert after[1] < before[1], (before, after)
    one_step = cp_sample(student, levels, obs[:5], torch.randn(5, 4, 7), 1)
    assert one_step.shape == (5, 4, 7) and torch.isfinite(one_step).all()
