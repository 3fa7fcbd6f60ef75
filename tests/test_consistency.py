"""Consistency-policy distillation's math (d3p_policy.consistency): the pseudo-Huber distance against
hand values, a student that starts as its teacher, finite gradients at level 0, a short
distillation that lowers both losses; a student checkpoint sampled in process (cp:K only) and served
(the same chunks, mode 'cp')."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ServerThread, make_policy, random_obs

from d3p_client import InvalidInput, PolicyClient
from d3p_policy import DiffusionPolicy, check_sampler, load_checkpoint, read_manifest, save_checkpoint
from d3p_policy.consistency import (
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
    student_from_teacher,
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
    student = student_from_teacher(policy.model)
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


def student_policy(seed: int = 4) -> DiffusionPolicy:
    """A consistency student of a random teacher whose target-level input is switched on, so a jump
    to a different level gives a different chunk (the untrained student would equal the teacher)."""
    teacher = make_policy(adaptor=False, seed=seed)
    student = student_from_teacher(teacher.model)
    with torch.no_grad():
        assert student.target_in is not None
        student.target_in.weight.normal_(0.0, 0.5)
    policy = DiffusionPolicy(teacher.spec, student.config, teacher.normalizer, teacher.schedule)
    policy.model.load_state_dict(student.state_dict())
    return policy.eval()


def test_a_student_checkpoint_round_trips_and_samples_only_cp(tmp_path: Path) -> None:
    path = save_checkpoint(student_policy(), tmp_path / "cp")
    manifest = read_manifest(path)
    assert manifest["network"]["consistency"] is True
    policy = load_checkpoint(path)
    obs = np.random.default_rng(0).uniform(-1, 1, (3, 19)).astype(np.float32)
    for k in (1, 3, 10):
        actions, chain = policy.sample(obs, f"cp:{k}", generator=torch.Generator().manual_seed(0))
        assert actions.shape == (3, 4, 7) and chain.nfe.tolist() == [k] * 3
        assert chain.levels[0] == cp_levels(10, k)
    # the target level is an input: one jump 10 -> 0 is not the first of three jumps (10 -> 7)
    with torch.no_grad():
        levels = Levels.of(policy.schedule)
        x, o = torch.randn(3, 4, 7), policy.normalizer.normalize_obs(torch.as_tensor(obs))
        top = torch.full((3,), 10)
        to0 = policy.model(x, levels.timesteps[top], o, torch.zeros(3, dtype=torch.int64))
        to7 = policy.model(x, levels.timesteps[top], o, torch.full((3,), 7))
        assert not torch.allclose(to0, to7)
        with pytest.raises(ValueError, match="target level"):
            policy.model(x, levels.timesteps[top], o)
    for bad, why in (
        ("fixed:5", r"consistency student: it runs only mode 'cp' \(sampler 'cp:K'\)"),
        ("d3p", "consistency student"),
        ("cp:0", "1..10"),
        ("cp:11", "1..10"),
    ):
        with pytest.raises(ValueError, match=why):
            check_sampler(bad, manifest)
    with pytest.raises(ValueError, match="consistency student"):
        policy.sample(obs, "fixed:5")
    base = save_checkpoint(make_policy(adaptor=False), tmp_path / "base")
    with pytest.raises(ValueError, match="needs a consistency student"):
        check_sampler("cp:1", read_manifest(base))
    with pytest.raises(ValueError, match="needs a consistency student"):
        load_checkpoint(base).sample(obs, "cp:1")


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_a_served_student_equals_in_process(tmp_path: Path, tiny_checkpoint: Path, transport: str) -> None:
    path = save_checkpoint(student_policy(), tmp_path / "cp", provenance={"note": "test student"})
    policy = load_checkpoint(path)
    server = ServerThread(policies=[f"cp={path}", f"tiny={tiny_checkpoint}"], max_batch_size=8)
    try:
        rng = np.random.default_rng(1)
        with PolicyClient(server.grpc_url if transport == "grpc" else server.http_url) as client:
            info = client.info("cp")
            assert info.default_mode == "cp" and not info.has_adaptor
            for seed, steps in ((0, 1), (1, 3), (2, 0)):  # steps 0: the mode's default, one jump
                obs = random_obs(rng)
                served = client.act(obs, policy="cp", mode="cp", steps=steps, seed=seed)
                flat = np.concatenate([obs[k].ravel() for k in policy.spec.obs_keys])[None]
                local, chain = policy.sample(flat, f"cp:{steps or 1}", generator=torch.Generator().manual_seed(seed))
                np.testing.assert_allclose(served.actions, local[0], rtol=0, atol=1e-5)
                assert served.nfe == (steps or 1) and list(served.levels) == chain.levels[0] and served.mode == "cp"
            assert client.act(random_obs(rng), policy="cp").nfe == 1  # the policy's default mode is cp
            with pytest.raises(InvalidInput, match="is a consistency student: it runs only mode 'cp'"):
                client.act(random_obs(rng), policy="cp", mode="fixed", steps=3)
            with pytest.raises(InvalidInput, match="mode 'cp' needs a consistency student"):
                client.act(random_obs(rng), policy="tiny", mode="cp", steps=1)
            assert client.act(random_obs(rng), policy="tiny", mode="fixed", steps=2).nfe == 2  # the other policy is unaffected
    finally:
        server.stop()
