"""The adaptor's warm start from the action gap (``d3p_training.rl.warmstart``, issue 35 item 5):
the steps a state needs, the budget it is held to, and its place in a D3P run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from d3p_policy import load_checkpoint
from d3p_policy.sampling import AdaptorStrides, sample_chain
from d3p_sim import make_env, run_episode
from d3p_training.evaluate import LocalPolicy
from d3p_training.rl.config import preset
from d3p_training.rl.trainer import Trainer
from d3p_training.rl.warmstart import action_gaps, steps_needed, warm_start_adaptor

GATE_BC = Path(__file__).resolve().parent.parent / "checkpoints" / "gate-bc"


def test_steps_needed_is_the_fewest_steps_within_tau_at_the_tightest_tau_the_budget_allows() -> None:
    # Row 0 lands within 0.1 at one step; row 1 needs three steps for 0.1, row 2 needs all ten.
    gaps = torch.tensor(
        [
            [0.1, 0.05, 0.02, 0.01, 0, 0, 0, 0, 0, 0],
            [0.9, 0.40, 0.10, 0.05, 0, 0, 0, 0, 0, 0],
            [0.9, 0.80, 0.70, 0.60, 0.5, 0.4, 0.3, 0.2, 0.15, 0],
        ]
    )
    steps, tau = steps_needed(gaps, budget=14 / 3)  # 1 + 3 + 10 = 14: τ = 0.1 exactly
    assert steps.tolist() == [1, 3, 10] and tau == pytest.approx(0.1)
    steps, tau = steps_needed(gaps, budget=10.0)  # any budget: τ = 0, the steps where each row's gap is gone
    assert steps.tolist() == [5, 5, 10] and tau == 0.0
    steps, _ = steps_needed(gaps, budget=1.0)
    assert steps.tolist() == [1, 1, 1]
    for budget in (2.0, 3.3, 5.5):
        steps, _ = steps_needed(gaps, budget)
        assert steps.float().mean() <= budget
        assert steps[0] <= steps[1] <= steps[2]  # the rows that land farther need more steps
    with pytest.raises(ValueError, match="budget"):
        steps_needed(gaps, budget=0.5)


@pytest.fixture(scope="module")
def gate_obs() -> tuple[object, torch.Tensor]:
    """The BC policy on gate and the normalised observations of 8 of its episodes (ten steps)."""
    torch.set_num_threads(1)
    base = load_checkpoint(GATE_BC)
    env = make_env("gate")
    obs: list[np.ndarray] = []
    for s in range(10_000_000, 10_000_008):
        run_episode(env, LocalPolicy(base, "fixed:10", s), seed=s, on_chunk=lambda t, o, solved: obs.append(np.asarray(o)) or {})
    env.close()
    return base, base.normalizer.normalize_obs(torch.as_tensor(np.stack(obs), dtype=torch.float32))


def test_the_gap_to_the_full_chain_shrinks_with_the_steps(gate_obs) -> None:
    base, obs = gate_obs
    gaps = action_gaps(base, obs[:64], draws=2, generator=torch.Generator().manual_seed(0))
    mean = gaps.mean(0)
    assert gaps.shape == (64, 10) and torch.all(gaps[:, -1] == 0)
    assert mean[0] > 2 * mean[1] > 0 and mean[1] > mean[4]  # one step lands far, two much nearer


def test_the_warm_start_spends_the_budget_and_more_steps_where_the_action_depends_on_them(gate_obs) -> None:
    base, obs = gate_obs
    torch.manual_seed(0)
    policy = base.with_adaptor(10.0, 0.7)
    ws = warm_start_adaptor(policy, obs, budget=1.6, max_observations=128, draws=2, seed=0, epochs=100)
    assert ws.observations == 128 < len(obs) and ws.nfe_after <= 1.6 and ws.nfe_after > 1.3  # the budget, spent
    assert policy.adaptor.log_std.item() == pytest.approx(0.7)  # exploration left as it was
    # The fitted adaptor gives the observations with the larger two-step gap more steps.
    gaps = action_gaps(policy, obs, draws=2, generator=torch.Generator().manual_seed(1))
    nfe = sample_chain(policy.model, policy.schedule, obs, AdaptorStrides(policy.adaptor), generator=torch.Generator().manual_seed(2)).nfe
    far = gaps[:, 1] > gaps[:, 1].median()
    assert nfe[far].float().mean() > nfe[~far].float().mean() + 0.2, (nfe[far].float().mean(), nfe[~far].float().mean())


def test_a_d3p_run_warm_starts_its_adaptor_once_when_stage_2_begins(tmp_path: Path) -> None:
    common = dict(
        iterations=3, n_envs=2, env_workers=1, horizon=40, critic_warmup_iterations=1, stage1_max_iterations=1,
        zeta1=1e9, threads=1, eval_every=None, save_every=1, adaptor_init_stride=10.0,
    )  # fmt: skip
    out = tmp_path / "run"
    Trainer(preset("gate", adaptor_warm_start_nfe=1.5, **common), GATE_BC, out).run()
    record = json.loads((out / "warm_start.json").read_text())
    assert record["iteration"] == 1 and record["env_steps"] == 0  # on stage 1's rollout: no extra episode
    assert record["nfe_after"] <= 1.5 and sum(record["steps_histogram"]) == record["observations"]
    state_before = (out / "warm_start.json").stat().st_mtime_ns
    Trainer(preset("gate", adaptor_warm_start_nfe=1.5, **{**common, "iterations": 4}), GATE_BC, out).run()
    assert (out / "warm_start.json").stat().st_mtime_ns == state_before  # resumed: not warm-started again
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["provenance"]["stages"]["warm_start"]["nfe_after"] == record["nfe_after"]


def test_the_warm_start_is_refused_where_there_is_no_adaptor_or_no_budget() -> None:
    with pytest.raises(ValueError, match="mode d3p"):
        preset("gate", mode="dppo", adaptor_warm_start_nfe=2.0)
    with pytest.raises(ValueError, match="at least 1"):
        preset("gate", adaptor_warm_start_nfe=0.5)
