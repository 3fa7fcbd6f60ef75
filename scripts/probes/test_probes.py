"""The probes' own tests, beside them (``testpaths`` includes this folder): each probe reads the
layout of what it probes, and a change to that layout would make it measure the wrong thing."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from d3p_sim import TASKS, TaskEnv, gate

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the probes are scripts, not a package
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))  # conftest's make_policy
import adaptor_spread  # noqa: E402
import episode_anatomy  # noqa: E402
import gate_oracle  # noqa: E402
import gate_signal  # noqa: E402
import hold_probe  # noqa: E402
import phase_nfe  # noqa: E402
import rollout_noise  # noqa: E402
import square_yaw_breakdown  # noqa: E402


def test_square_breakdown_reads_the_hold_from_an_episode_record() -> None:
    """The hold starts at the chunk holding the first successful step; its share of successful
    steps is the return over the steps left to the horizon."""
    mod = square_yaw_breakdown
    horizon, ta = TASKS["square"].horizon, TASKS["square"].act_steps
    row = {"nfe": [10] * 10 + [6, 4] * ((horizon // ta - 10) // 2), "first_success_step": 10 * ta + ta - 1, "return": 150.0}
    assert mod.hold_nfe(row) == pytest.approx(5.0)  # chunk 10 on: 6, 4, 6, 4, ...
    assert mod.hold_kept(row) == pytest.approx(150.0 / (horizon - row["first_success_step"]))
    assert mod.hold_kept({**row, "return": float(horizon - row["first_success_step"])}) == 1.0


@pytest.mark.parametrize("task", ["lift", "can", "square"])
def test_hold_probe_parts_are_the_flat_observation(task: str) -> None:
    """The probe resets one robosuite key at a time, so its parts must tile the flat observation in
    d3p_sim's order; a change to the observation layout would make it reset the wrong features."""
    env = TaskEnv(task)
    try:
        flat = env.reset(seed=3)
        parts = hold_probe.groups(task, env.obs_dict)
        assert max(b for _, b in parts.values()) == flat.size
        for key, (a, b) in parts.items():
            np.testing.assert_array_equal(flat[a:b], np.asarray(env.obs_dict[key], dtype=flat.dtype), err_msg=key)
    finally:
        env.close()


def test_phase_nfe_splits_each_episode_at_its_first_success() -> None:
    """Two episodes of four chunks in two envs, one after the other in time: an episode's NFE before
    its first successful chunk and from it on; one solved in its first chunk or never has no before."""
    phases = phase_nfe.phases
    success = np.array([[0, 1], [1, 1], [0, 0], [1, 0], [0, 0], [0, 0], [0, 0], [0, 0]], dtype=bool)
    nfe = np.array([[4, 10], [6, 2], [6, 2], [8, 2], [3, 3], [3, 3], [3, 3], [3, 3]])
    out = phases(success, nfe, chunks=4)
    assert out["success"] == [1.0, 1.0, 0.0, 0.0]  # (episode 0: env 0, env 1), (episode 1: env 0, env 1)
    assert out["before"] == [4.0]  # env 0's first episode: chunk 0; env 1's was solved in chunk 0
    assert out["hold"] == [pytest.approx(20 / 3)]  # chunks 1-3 (6, 6, 8), the success lost in chunk 2 included


def test_gate_oracle_spends_the_inside_count_only_in_its_phases() -> None:
    """The allocation asks for the inside count exactly where the mass is in the named phases."""

    assert gate_oracle.phase_of(np.array([gate.DECIDE_X - 0.1, 0.0, 1.0, 0.0])) == "decide"
    assert gate_oracle.phase_of(np.array([gate.DECIDE_X + 0.1, 0.2, 0.3, 1.0])) == "turn"
    assert gate_oracle.phase_of(np.array([-0.7, 0.0, 1.0, 0.0])) == "approach"
    asked = []

    class Policy:  # records the sampler each chunk was asked with
        spec = type("Spec", (), {"act_steps": 4})()

        def stream(self, sampler, generator):
            def sample(obs):
                asked.append(sampler)
                chain = type("Chain", (), {"nfe": np.array([int(sampler.split(":")[1])]), "levels": [[]]})()
                return np.zeros((1, 4, 2)), chain

            return sample

    act = gate_oracle.allocated(Policy(), 1, 3, ("turn",), seed=0)
    act(np.array([-0.7, 0.0, 1.0, 0.0]))
    act(np.array([gate.DECIDE_X + 0.1, 0.2, 0.3, 1.0]))
    assert asked == ["fixed:1", "fixed:3"]


def test_gate_nfe_by_phase_reads_a_fixed_sampler_as_flat() -> None:
    """A fixed count spends the same NFE in every phase: both ratios are 1."""
    root = Path(__file__).resolve().parents[2]
    r = gate_oracle.nfe_by_phase(root / "checkpoints" / "gate-bc", "fixed:2", episodes=3, seed=100_000)
    assert r["nfe_mean"] == 2.0 and r["turn_over_rest"] == 1.0 and r["critical_over_rest"] == 1.0
    assert set(r["nfe_by_phase"]) <= set(gate.PHASES) and {"start", "turn"} <= set(r["nfe_by_phase"])


def test_gate_signal_allocates_steps_by_phase() -> None:
    """gate_signal's allocations give each chunk the count of the phase it is asked for in, one
    elsewhere, and its batched sampler returns one chunk per row for mixed counts."""
    import torch

    from d3p_policy import load_checkpoint

    choose = gate_signal.allocation({"start": 2, "turn": 3})
    assert list(choose(None, ["start", "approach", "turn", "goal"], None)) == [2, 1, 3, 1]
    root = Path(__file__).resolve().parents[2]
    policy = load_checkpoint(root / "checkpoints" / "gate-bc")
    obs = np.array([[-0.8, 0.0, 0.0, 0.0], [-0.3, 0.2, 1.0, 0.5]], np.float32)
    a = gate_signal.sample(policy, obs, np.array([1, 10]), 0.0, 0.0, torch.Generator().manual_seed(0))
    assert a.shape == (2, 4, 2) and np.all(np.abs(a) <= 1.0)
    r = gate_signal.episodes(policy, gate_signal.allocation({}), 4, 100_000, "inference")
    assert r["ks"].shape == (20, 4) and np.all(r["ks"] == 1) and r["phases"][0].tolist() == ["start"] * 4


def test_episode_anatomy_replays_the_evaluated_episode() -> None:
    """An episode replayed by the probe is the one ``evaluate`` runs for that seed and sampler, and
    its phase steps cover the whole horizon."""
    import torch

    from d3p_policy import load_checkpoint
    from d3p_sim import make_env
    from d3p_training.evaluate import episode_record

    torch.set_num_threads(1)
    ckpt = Path(__file__).resolve().parents[2] / "checkpoints" / "lift-bc"
    env = make_env("lift")
    row = episode_record(load_checkpoint(ckpt), env, "fixed:2", 100_003)
    env.close()
    a = episode_anatomy.anatomy(str(ckpt), "fixed:2", 100_003)
    assert (a["success"], a["return"]) == (row["success"], row["return"])
    assert sum(a["steps_by_phase"].values()) == TASKS["lift"].horizon
    assert 0.0 <= a["still_share"] <= 1.0 and a["last_phase"] in a["steps_by_phase"]


def test_rollout_noise_chains_are_the_policys_chain_at_eta_0_and_sample_around_it_above() -> None:
    import torch

    from d3p_policy import load_checkpoint

    ckpt = Path(__file__).resolve().parents[2] / "checkpoints" / "lift-bc"
    policy = load_checkpoint(ckpt)
    obs = np.zeros((3, policy.spec.obs_dim), np.float32)
    mine, nfe = rollout_noise.chain_actions(policy, obs, 2, 0.0, 0.0, torch.Generator().manual_seed(5))
    theirs, chain = policy.sample(obs, "fixed:2", generator=torch.Generator().manual_seed(5))
    np.testing.assert_allclose(mine, theirs, atol=1e-6)
    assert nfe.tolist() == chain.nfe.tolist() == [2, 2, 2]
    noisy, _ = rollout_noise.chain_actions(policy, obs, 2, 1.0, 0.1, torch.Generator().manual_seed(5))
    assert not np.allclose(noisy, theirs, atol=1e-3)  # eta 1 and the floor do sample
    row = rollout_noise.episode(str(ckpt), 110_000, 1, 1.0, 0.1, horizon=8)
    assert row["k"] == 1 and isinstance(row["success"], bool) and 0 <= row["return"] <= 8
    with pytest.raises(Exception, match="K:ETA:STD_MIN"):
        rollout_noise.parse_chain("2:1.0")


def test_adaptor_spread_reads_the_chain_the_mean_stride_serves() -> None:
    """A constant mean stride of 6.4 serves 10 -> 4 -> 0 on every state (two steps, no spread); a
    head that moves the mean with the state shows the spread, and drawing the stride from a wide
    Gaussian gives chains of other lengths."""
    import torch
    from conftest import make_policy

    policy = make_policy(adaptor=True)
    obs = np.random.default_rng(0).normal(size=(64, policy.spec.obs_dim)).astype(np.float32)
    with torch.no_grad():
        policy.adaptor.head.weight.zero_()
        policy.adaptor.head.bias.fill_(6.4)
        policy.adaptor.log_std.fill_(1.0)
    out = adaptor_spread.spread(policy, obs, seed=0)
    assert out["served_nfe"] == {"2": 64} and out["served_first_level"] == {"4": 64}
    assert [s["levels"] for s in out["per_step"]] == [{"10": 64}, {"4": 64}]
    assert out["per_step"][0]["mean_stride"]["std"] == pytest.approx(0.0, abs=1e-6)
    assert len(out["drawn_stride_nfe"]) > 1  # std e: strides from below 1 to above 10
    with torch.no_grad():
        policy.adaptor.head.weight.normal_(0.0, 1.0)
    moved = adaptor_spread.spread(policy, obs, seed=0)["per_step"][0]["mean_stride"]
    assert moved["std"] > 0.1 and moved["min"] < moved["max"]
