"""D3P / DPPO training: the RL arithmetic against hand-computed values, the rollout's bookkeeping,
stage switching, and short real runs on Lift (end to end, and killed then resumed)."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ServerThread, last_logged, log_column, make_checkpoint, make_policy, random_obs, wait_for

from d3p_policy import load_checkpoint, read_manifest
from d3p_policy.networks import next_level
from d3p_training.rl.config import RLConfig, preset
from d3p_training.rl.ppo import (
    RunningRewardScaler,
    adaptor_reward,
    clip_coefficient,
    clipped_pg_loss,
    denoise_discount,
    dppo_policy_loss,
    gae,
    rollout_gae,
)
from d3p_training.rl.rollout import Transitions, chain_log_prob, episode_chunk_steps, sample_chains
from d3p_training.rl.trainer import LOG_FIELDS, TIMING_FIELDS, StageState, epochs_for, next_stage, nfe_plateau

# --- GAE ---------------------------------------------------------------------------------------


def test_gae_matches_hand_computation() -> None:
    r = np.array([1.0, 0.0, 2.0])
    v = np.array([0.5, 0.2, 0.1])
    nv = np.array([0.2, 0.1, 0.3])
    done = np.array([0, 0, 1])
    adv, ret = gae(r, v, nv, done, gamma=0.9, lam=0.8)
    # t=2 (terminal): 2 - 0.1 = 1.9; t=1: 0 + 0.9*0.1 - 0.2 + 0.72*1.9; t=0: 1 + 0.9*0.2 - 0.5 + 0.72*A1
    a2 = 1.9
    a1 = -0.11 + 0.72 * a2
    a0 = 0.68 + 0.72 * a1
    np.testing.assert_allclose(adv, [a0, a1, a2], rtol=1e-12)
    np.testing.assert_allclose(ret, adv + v)


def test_gae_time_limit_bootstraps_but_does_not_carry() -> None:
    r = np.array([1.0, 1.0])
    v = np.array([0.0, 0.0])
    nv = np.array([5.0, 7.0])
    adv, _ = gae(r, v, nv, dones=np.array([1, 1]), gamma=0.5, lam=1.0, terminals=np.array([0, 0]))
    np.testing.assert_allclose(adv, [1 + 0.5 * 5, 1 + 0.5 * 7])  # bootstrapped, nothing flows across the end
    adv_t, _ = gae(r, v, nv, dones=np.array([1, 1]), gamma=0.5, lam=1.0)
    np.testing.assert_allclose(adv_t, [1.0, 1.0])  # terminal: no bootstrap


def test_gae_works_per_env_column() -> None:
    r = np.array([[1.0, 0.0], [0.0, 1.0]])
    v = np.zeros((2, 2))
    nv = np.zeros((2, 2))
    done = np.array([[0, 0], [1, 1]])
    adv, _ = gae(r, v, nv, done, gamma=0.5, lam=0.5)
    np.testing.assert_allclose(adv, [[1.0, 0.25], [0.0, 1.0]])


def test_running_reward_scaler_divides_by_return_std() -> None:
    s = RunningRewardScaler(num_envs=1, gamma=0.5)
    rewards = np.array([[1.0], [1.0], [1.0]])
    firsts = np.array([[True], [False], [False]])
    out = s(rewards, firsts)
    rets = np.array([1.0, 1.5, 1.75])  # discounted returns so far
    np.testing.assert_allclose(out, rewards / np.sqrt(rets.var() + 1e-8))


def test_running_reward_scaler_scale_reads_without_updating() -> None:
    s = RunningRewardScaler(num_envs=1, gamma=0.5)
    assert s.scale == pytest.approx(1.0)  # before any rewards: var 1
    s(np.array([[1.0], [3.0]]), np.array([[True], [False]]))
    state = s.state_dict()
    assert s.scale == pytest.approx(1.0 / math.sqrt(np.var([1.0, 3.5]) + 1e-8))
    assert s.scale == s.scale and s.state_dict() == state


def test_rollout_gae_takes_the_next_step_or_the_end_observation() -> None:
    # Two envs, three chunk steps. Env 0's episode ends after step 1 (V of its end observation: 4)
    # and a new one runs step 2 to the rollout's end (end observation: 6); env 1's one episode
    # ends after step 2 (end observation: 8).
    r = np.array([[1.0, 0.0], [0.0, 0.0], [2.0, 1.0]])
    v = np.array([[0.5, 1.0], [0.2, 1.0], [0.1, 1.0]])
    last = np.array([[9.0, 9.0], [4.0, 9.0], [6.0, 8.0]])  # only read where an episode ended
    done = np.array([[False, False], [True, False], [True, True]])
    g, lam = 0.9, 0.8
    adv, ret = rollout_gae(r, v, last, done, g, lam, bootstrap_at_horizon=True)
    a = np.zeros((3, 2))
    a[2, 0] = 2.0 + g * 6.0 - 0.1
    a[1, 0] = 0.0 + g * 4.0 - 0.2  # nothing flows back from the next episode
    a[0, 0] = 1.0 + g * 0.2 - 0.5 + g * lam * a[1, 0]
    a[2, 1] = 1.0 + g * 8.0 - 1.0
    a[1, 1] = 0.0 + g * 1.0 - 1.0 + g * lam * a[2, 1]
    a[0, 1] = 0.0 + g * 1.0 - 1.0 + g * lam * a[1, 1]
    np.testing.assert_allclose(adv, a, rtol=1e-12)
    np.testing.assert_allclose(ret, a + v)
    terminal, _ = rollout_gae(r, v, last, done, g, lam, bootstrap_at_horizon=False)
    np.testing.assert_allclose(terminal[2], [2.0 - 0.1, 1.0 - 1.0])  # an end is not bootstrapped
    np.testing.assert_allclose(terminal[1, 0], -0.2)


# --- PPO losses ------------------------------------------------------------------------------------


def test_clipped_pg_loss_hand_values() -> None:
    logp_old = torch.zeros(2)
    logp_new = torch.log(torch.tensor([1.5, 0.5]))
    adv = torch.tensor([1.0, -1.0])
    loss, st = clipped_pg_loss(logp_new, logp_old, adv, 0.2)
    # sample 1: min(1.5, 1.2) = 1.2 → −1.2; sample 2: min(−0.5, −0.8) = −0.8 → +0.8
    assert loss.item() == pytest.approx((-1.2 + 0.8) / 2)
    assert st.clipfrac == 1.0 and st.ratio == pytest.approx(1.0)


def test_dppo_loss_normalises_then_discounts() -> None:
    env_adv = torch.tensor([1.0, 3.0])
    disc = torch.tensor([0.99, 1.0])
    lp = torch.zeros(2, requires_grad=True)
    loss, _ = dppo_policy_loss(lp, lp.detach(), env_adv, disc, torch.tensor([0.01, 0.01]))
    a = np.array([-1.0, 1.0]) / math.sqrt(2)  # (x − mean) / std with Bessel's correction
    assert loss.item() == pytest.approx(-(a[0] * 0.99 + a[1]) / 2, rel=1e-5)
    loss.backward()
    np.testing.assert_allclose(lp.grad.numpy(), [-a[0] * 0.99 / 2, -a[1] / 2], rtol=1e-5)


def test_denoise_discount_counts_steps_left() -> None:
    d = denoise_discount(torch.tensor([3, 3, 3, 1]), torch.tensor([0, 1, 2, 0]), 0.9)
    np.testing.assert_allclose(d.numpy(), [0.81, 0.9, 1.0, 1.0])


def test_clip_schedule_grows_from_base_to_coef() -> None:
    n = 10
    assert clip_coefficient(10, n, 0.001, 0.01, 3.0) == pytest.approx(0.001)
    assert clip_coefficient(1, n, 0.001, 0.01, 3.0) == pytest.approx(0.01)
    u = 5 / 9
    assert clip_coefficient(5, n, 0.001, 0.01, 3.0) == pytest.approx(0.001 + 0.009 * (math.exp(3 * u) - 1) / (math.exp(3) - 1))
    vals = clip_coefficient(torch.arange(10, 0, -1).float(), n, 0.001, 0.01, 3.0)
    assert torch.all(vals[1:] > vals[:-1])


# --- the adaptor's reward (eq. 5) ----------------------------------------------------------------


def test_adaptor_reward_for_each_sign_of_the_advantage() -> None:
    a, b, g = 1.0, 0.2, 0.95
    pos = adaptor_reward(np.array([0.5]), np.array([1]), np.array([4]), a, b, g)[0]
    assert pos == pytest.approx(0.5 * g**4 + 0.2 * g**4)
    neg = adaptor_reward(np.array([-0.5]), np.array([0]), np.array([4]), a, b, g)[0]
    assert neg == pytest.approx(-0.5 * g**-4)
    zero = adaptor_reward(np.array([0.0]), np.array([1]), np.array([4]), a, b, g)[0]
    assert zero == pytest.approx(0.2 * g**4)
    # Whatever the sign, fewer steps earn more (or lose less).
    for adv in (-0.5, 0.5):
        short, long_ = adaptor_reward(np.array([adv, adv]), np.array([1, 1]), np.array([3, 10]), a, b, g)
        assert short > long_


# --- rollout bookkeeping --------------------------------------------------------------------------


@pytest.mark.parametrize("stride", [-3.0, 0.0, 0.4, 0.99, 1.0, 1.7, 2.0, 3.5, 9.9, 10.0, 50.0])
def test_level_update_never_stalls(stride: float) -> None:
    level = torch.arange(1, 11)
    j = next_level(level, torch.full((10,), stride))
    assert torch.all(j < level) and torch.all(j >= 0)
    assert torch.equal(j, torch.clamp(level - max(math.floor(stride), 1), min=0))


def _rollout_chains(adaptive: bool, seed: int = 0):
    policy = make_policy(adaptor=True, seed=seed)
    from d3p_policy import FixedSteps
    from d3p_training.rl.critics import AdaptorCritic

    cfg = RLConfig(task="lift")
    sched = policy.schedule
    tables = (sched.level_timesteps(), sched.level_alpha_bars())
    rng = np.random.default_rng(seed)
    obs = policy.normalizer.normalize_obs(torch.as_tensor(np.stack([np.concatenate(list(random_obs(rng).values())) for _ in range(6)])))
    critic = AdaptorCritic(19, 4, 7, 10)
    x0, nfe, records = sample_chains(
        policy, tables, obs, cfg, torch.Generator().manual_seed(seed), critic, None if adaptive else FixedSteps(sched, 10)
    )
    return policy, cfg, tables, obs, nfe, records


@pytest.mark.parametrize("adaptive", [True, False])
def test_chain_log_prob_is_the_sum_over_its_transitions(adaptive: bool) -> None:
    policy, cfg, tables, obs, nfe, records = _rollout_chains(adaptive)
    env = torch.cat([r["env"] for r in records])
    cat = {k: torch.cat([r[k] for r in records]) for k in records[0]}
    t = Transitions(step=torch.zeros_like(env), env=env, pos=cat["pos"], length=nfe[env], x_from=cat["x_from"], x_to=cat["x_to"],
                    level_from=cat["level_from"], level_to=cat["level_to"], logp=cat["logp"], stride=cat["stride"],
                    logp_stride=cat["logp_stride"], value_stride=cat["value_stride"])  # fmt: skip
    with torch.no_grad():
        chain = chain_log_prob(policy, tables, obs[env], t, env, obs.shape[0], cfg)
    recorded = torch.zeros(obs.shape[0]).index_add_(0, env, t.logp)
    torch.testing.assert_close(chain, recorded, atol=1e-5, rtol=1e-5)
    # Each chain runs from the top level to 0, one recorded transition per NFE, always descending.
    assert torch.all(t.level_to < t.level_from)
    for e in range(obs.shape[0]):
        mine = t.level_from[env == e].tolist() + [t.level_to[env == e][-1].item()]
        assert mine[0] == 10 and mine[-1] == 0 and len(mine) - 1 == nfe[e].item()
    if not adaptive:
        assert torch.all(nfe == 10)
    else:
        assert nfe.float().std() > 0 or nfe.min() < 10  # the randomised adaptor takes strides > 1


# --- stages ---------------------------------------------------------------------------------------


def test_episode_chunk_steps_cut_the_last_chunk_at_the_horizon() -> None:
    assert episode_chunk_steps(10, "lift", 4) == [4, 4, 2]
    assert episode_chunk_steps(8, "lift", 4) == [4, 4]
    assert episode_chunk_steps(3, "lift", 8) == [3]
    # None: the task's own horizon, covered exactly.
    from d3p_sim import get_task

    steps = episode_chunk_steps(None, "square", 8)
    assert sum(steps) == get_task("square").horizon and all(0 < n <= 8 for n in steps)


def test_stage_switching_on_synthetic_statistics() -> None:
    cfg = preset("lift", critic_warmup_iterations=2, zeta1=100.0)  # ζ2 = 4.0
    st = StageState()
    st = next_stage(st, cfg, iteration=0, return_mean=250.0, nfe_mean=10.0)
    assert st.stage == 1  # the critic is still warming up
    st = next_stage(st, cfg, iteration=1, return_mean=90.0, nfe_mean=10.0)
    assert st.stage == 1  # return below ζ1
    st = next_stage(st, cfg, iteration=2, return_mean=150.0, nfe_mean=10.0)
    assert st.stage == 2 and st.stage2_iteration == 3
    st = next_stage(st, cfg, iteration=3, return_mean=150.0, nfe_mean=4.5)
    assert st.stage == 2
    st = next_stage(st, cfg, iteration=4, return_mean=10.0, nfe_mean=3.9)
    assert st.stage == 3 and st.stage3_iteration == 5
    st = next_stage(st, cfg, iteration=5, return_mean=10.0, nfe_mean=9.0)
    assert st.stage == 3  # switches are one-way
    assert [s["to"] for s in st.switches] == [2, 3]
    assert epochs_for(2, cfg) == cfg.update_epochs and epochs_for(3, cfg) == cfg.slow_epochs
    dppo = preset("lift", mode="dppo")
    assert next_stage(StageState(), dppo, iteration=10, return_mean=1e6, nfe_mean=1.0).stage == 1


def test_stage1_budget_starts_stage2_below_zeta1() -> None:
    cfg = preset("square", stage1_max_iterations=4)  # ζ1 = 187
    st = StageState()
    for it in range(3):
        st = next_stage(st, cfg, iteration=it, return_mean=150.0, nfe_mean=10.0)
        assert st.stage == 1
    st = next_stage(st, cfg, iteration=3, return_mean=150.0, nfe_mean=10.0)
    assert st.stage == 2 and st.stage2_iteration == 4
    assert "stage1_max_iterations" in st.switches[-1]["reason"]
    # Without the budget the paper's rule alone holds: the same statistics never leave stage 1.
    plain = StageState()
    for it in range(50):
        plain = next_stage(plain, preset("square"), iteration=it, return_mean=150.0, nfe_mean=10.0)
    assert plain.stage == 1
    with pytest.raises(ValueError, match="stage1_max_iterations"):
        preset("square", stage1_max_iterations=0)


def test_nfe_plateau_waits_for_two_windows_and_an_nfe_that_stopped_moving() -> None:
    falling = [6.0 - 0.2 * i for i in range(20)]
    assert nfe_plateau(falling[:9], window=5, tol=0.05) is None  # fewer than two windows
    assert nfe_plateau(falling, window=5, tol=0.05) is None  # still falling by 1.0 a window
    flat = [5.0, 4.0, 3.1, 3.0, 3.05, 3.0, 2.98, 3.02, 3.0, 3.0]
    got = nfe_plateau(flat, window=4, tol=0.05)
    assert got is not None and got["nfe_mean_last"] == pytest.approx(3.0) and got["nfe_mean_before"] == pytest.approx(3.0375)
    assert nfe_plateau(flat, window=4, tol=0.0) is None  # by 0.0375 it still fell, beyond a zero tolerance
    rising = [1.0 + 0.1 * i for i in range(10)]
    assert nfe_plateau(rising, window=5, tol=0.05) is None  # still rising by 0.5 a window: learning, not a plateau
    risen = [1.0, 1.5, 2.0, 2.5, 2.9, 3.0, 3.02, 2.98, 3.0, 3.01, 3.0, 2.99]
    got = nfe_plateau(risen, window=4, tol=0.05)  # flat after the rise: 3.0 against 2.975 before
    assert got is not None and got["nfe_mean_last"] == pytest.approx(3.0) and got["nfe_mean_before"] == pytest.approx(2.975)
    with pytest.raises(ValueError, match="nfe_plateau_window needs mode d3p"):
        preset("lift", mode="dppo", nfe_plateau_window=10)
    with pytest.raises(ValueError, match="nfe_plateau_window must be >= 1"):
        preset("lift", nfe_plateau_window=0)
    with pytest.raises(ValueError, match="nfe_plateau_tol"):
        preset("lift", nfe_plateau_window=10, nfe_plateau_tol=-0.1)


def test_presets_carry_the_papers_task_numbers() -> None:
    assert (preset("can").zeta2, preset("can").beta) == (4.0, 0.2)
    assert (preset("square").zeta2, preset("square").beta) == (5.0, 0.06)


def test_zeta1_is_calibrated_to_the_experts_return() -> None:
    """ζ1 = 0.8 × the scripted expert's mean return (horizon − first success), from the committed
    demonstration stats: the rule in config.PRESETS, checked against the numbers it was made from."""
    root = Path(__file__).resolve().parents[1]
    for task, horizon in (("lift", 300), ("can", 300), ("square", 400)):
        stats = json.loads((root / "results" / "collect" / f"{task}.json").read_text())
        first_success = stats["mean_length"] - 21  # demos stop 20 steps after the first success
        assert preset(task).zeta1 == pytest.approx(0.8 * (horizon - first_success), abs=1.0), task
    with pytest.raises(ValueError, match="no RL preset"):
        preset("transport")
    with pytest.raises(ValueError, match="unknown RL config fields"):
        RLConfig.from_dict({"task": "lift", "zeta3": 1})


# --- real runs on Lift ----------------------------------------------------------------------------


def _rl_args(base: Path, out: Path, iterations: int) -> list[str]:
    return [sys.executable, "-m", "d3p_training.cli", "rl", "--task", "lift", "--checkpoint", str(base), "--out", str(out),
            "--iterations", str(iterations), "--n-envs", "2", "--env-workers", "2", "--horizon", "12",
            "--set", "critic_warmup_iterations=1", "--set", "zeta1=-1", "--set", "save_every=1",
            "--set", "batch_size=64", "--set", "adaptor_batch_size=64", "--set", "batch_reference_chunk_steps=null", "--set", "threads=1"]  # fmt: skip


@pytest.mark.slow
def test_sigterm_stops_a_run_after_its_iteration_saved(tmp_path: Path) -> None:
    """Between two checkpoints (save_every 1000), SIGTERM still loses nothing: the run saves the
    iteration it was in, exits 143 so that a pipeline stops, and resumes from there."""
    base = make_checkpoint(tmp_path / "base", adaptor=False)
    out = tmp_path / "rl"

    def args(iterations: int) -> list[str]:
        return [a if a != "save_every=1" else "save_every=1000" for a in _rl_args(base, out, iterations)]

    proc = subprocess.Popen(args(1000), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: last_logged(out / "log.csv") >= 1, timeout=180, what="two logged iterations")
        assert not (out / "resume.json").exists()  # no checkpoint yet: what SIGTERM saves is all there is
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, stderr[-3000:]
    assert "stopped by SIGTERM after iteration" in stderr
    logged = log_column(out / "log.csv", "iteration")
    saved = read_manifest(out)["provenance"]["iterations"]
    assert saved == len(logged) and logged == list(range(saved))  # the iteration in progress finished and was saved
    assert json.loads(stdout.strip().splitlines()[-2])["interrupted"] is True
    done = subprocess.run(args(saved + 1), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"resuming from iteration {saved}" in done.stdout
    assert log_column(out / "log.csv", "iteration") == list(range(saved + 1))


@pytest.mark.slow
def test_two_iteration_d3p_run_loads_in_evaluate_and_server(tmp_path: Path) -> None:
    base = make_checkpoint(tmp_path / "base", adaptor=False)
    out = tmp_path / "d3p"
    done = subprocess.run(_rl_args(base, out, 2), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = (out / "log.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("iteration,stage")
    m = read_manifest(out)
    assert m["adaptor"]["trained"] is True and m["provenance"]["stage"] == "d3p"
    # 2 envs x 2 episodes x 12 env steps (3 chunks of Ta = 4) per iteration, counted as env steps.
    import csv

    log = list(csv.DictReader((out / "log.csv").open()))
    assert [(int(r["chunk_steps"]), int(r["env_steps"]), int(r["env_steps_total"])) for r in log] == [(12, 48, 48), (12, 48, 96)]
    assert m["provenance"]["env_steps"] == 96 and m["provenance"]["env_steps_per_s"] > 0
    assert m["provenance"]["stages"]["switches"][0]["to"] == 2
    policy = load_checkpoint(out)
    assert policy.adaptor is not None
    # The policy at the stage switch is kept as the run's paired fixed-step (DPPO) baseline.
    s1 = read_manifest(out / "stage1")
    assert s1["adaptor"]["trained"] is False and s1["provenance"]["stage"] == "dppo"
    assert s1["provenance"]["iterations"] == m["provenance"]["stages"]["switches"][0]["iteration"]
    assert load_checkpoint(out / "stage1").spec == policy.spec

    from d3p_training.evaluate import EvalConfig, evaluate

    res = evaluate(EvalConfig(checkpoint=out, out=tmp_path / "eval", samplers=["d3p"], episodes=1, workers=1, horizon=8))
    assert res["samplers"]["d3p"]["episodes"] == 1

    from d3p_client import PolicyClient

    s = ServerThread(policies=[f"lift-d3p={out}"])
    try:
        with PolicyClient(s.grpc_url) as c:
            info = c.info()
            assert info.has_adaptor and info.adaptor_trained and info.default_mode == "d3p"
            r = c.act(random_obs(np.random.default_rng(0)), seed=3)
            assert 1 <= r.nfe <= 10 and r.mode == "d3p"
    finally:
        s.stop()


@pytest.mark.slow
def test_d3p_run_stops_at_the_nfe_plateau_and_stays_stopped(tmp_path: Path) -> None:
    base = make_checkpoint(tmp_path / "base", adaptor=False)
    out = tmp_path / "d3p"
    # A tolerance no NFE can beat: the plateau is declared after the first two stage-2 iterations.
    args = [*_rl_args(base, out, 20), "--set", "nfe_plateau_window=1", "--set", "nfe_plateau_tol=100"]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    log = list(csv.DictReader((out / "log.csv").open()))
    stages = [int(r["stage"]) for r in log]
    assert stages.count(2) == 2 and len(log) < 20  # stopped at the second stage-2 iteration
    prov = read_manifest(out)["provenance"]
    stopped = prov["stages"]["stopped"]
    assert stopped["reason"] == "rollout NFE plateau" and stopped["iteration"] == len(log) == prov["iterations"]
    assert stopped["nfe_mean_last"] == pytest.approx(float(log[-1]["nfe_mean"]), abs=1e-4)
    # Rerun with the same line: nothing more is trained, the log keeps its rows.
    again = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert len(list(csv.DictReader((out / "log.csv").open()))) == len(log)
    assert read_manifest(out)["provenance"]["iterations"] == len(log)
    # Without the rule the same run trains on to its iteration count.
    on = subprocess.run(_rl_args(base, out, len(log) + 1), capture_output=True, text=True, timeout=300)
    assert on.returncode == 0, on.stderr[-3000:]
    assert "does not hold under this config" in on.stdout
    assert read_manifest(out)["provenance"]["iterations"] == len(log) + 1
    assert read_manifest(out)["provenance"]["stages"]["stopped"] is None


@pytest.mark.slow
def test_rl_killed_mid_run_resumes_from_last_checkpoint(tmp_path: Path) -> None:
    base = make_checkpoint(tmp_path / "base", adaptor=False)
    out = tmp_path / "rl"
    proc = subprocess.Popen(_rl_args(base, out, 1000), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 180
        while time.time() < deadline:
            if (out / "resume.json").exists() and read_manifest(out)["provenance"]["iterations"] >= 3:
                break
            time.sleep(0.2)
        else:
            pytest.fail("no checkpoint at 3 iterations within 180 s")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # Resume reads the resume state; a kill in the middle of a save is finished (or its staged
    # checkpoint dropped) on resume, so the resume point is the state's iteration.
    saved = int(json.loads((out / "resume.json").read_text())["state"]["iteration"])
    done = subprocess.run(_rl_args(base, out, saved + 2), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"resuming from iteration {saved}" in done.stdout
    iters = log_column(out / "log.csv", "iteration")
    assert iters == list(range(saved + 2))  # every iteration once; nothing from the lost stretch
    assert read_manifest(out)["provenance"]["iterations"] == saved + 2
    cfg = json.loads((out / "rl_config.json").read_text())
    assert cfg["n_envs"] == 2 and cfg["iterations"] == saved + 2
    # A changed config is refused rather than silently mixed into the run.
    bad = subprocess.run([*_rl_args(base, out, saved + 3), "--set", "beta=0.5"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "different config" in bad.stderr
    # How long it runs may change on resume: the iteration count and the stage-1 budget.
    longer = subprocess.run(
        [*_rl_args(base, out, saved + 3), "--set", "stage1_max_iterations=1"], capture_output=True, text=True, timeout=300
    )
    assert longer.returncode == 0, longer.stderr[-3000:]
    assert json.loads((out / "rl_config.json").read_text())["stage1_max_iterations"] == 1


def test_d3p_trainer_starts_the_adaptor_at_c_steps(tmp_path: Path) -> None:
    from d3p_policy import AdaptorStrides, sample_chain
    from d3p_training.rl.trainer import Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    for stride in (1.5, 1.9):
        tr = Trainer(preset("lift", adaptor_init_stride=stride, adaptor_init_log_std=-0.5), base, tmp_path / f"out{stride}")
        assert tr.policy.adaptor is not None
        assert tr.policy.adaptor.head.bias.item() == pytest.approx(stride)
        assert tr.policy.adaptor.log_std.item() == pytest.approx(-0.5)
        obs = torch.randn(32, 19)
        chain = sample_chain(tr.policy.model, tr.policy.schedule, obs, AdaptorStrides(tr.policy.adaptor))
        assert torch.all(chain.nfe == 10)  # deterministic strides: all N levels, whatever the mean in [1, 2)
    dppo = Trainer(preset("lift", mode="dppo"), base, tmp_path / "dppo")
    assert dppo.policy.adaptor is None and dppo.adaptor_critic is None


def test_minibatches_keep_the_papers_updates_per_epoch_at_any_rollout_size() -> None:
    cfg = RLConfig(task="square")
    assert (cfg.batch_size, cfg.adaptor_batch_size, cfg.batch_reference_chunk_steps) == (10_000, 40_000, 16_000)
    assert cfg.minibatch_size(cfg.batch_size, 16_000) == 10_000  # the paper's rollout: its batch
    assert cfg.minibatch_size(cfg.batch_size, 3_200) == 2_000  # 16 envs x 2 Square episodes: 32,000 / 2,000 = 16 per epoch
    assert cfg.minibatch_size(cfg.adaptor_batch_size, 3_200) == 8_000  # NFE 5: 16,000 / 8,000 = 2, as the paper's 80k / 40k
    assert cfg.minibatch_size(10, 1) == 1  # never empty
    assert RLConfig(task="lift", batch_reference_chunk_steps=None).minibatch_size(64, 3_200) == 64
    with pytest.raises(ValueError, match="batch_reference_chunk_steps"):
        RLConfig(task="lift", batch_reference_chunk_steps=0)


class _FakeEnvs:
    """Stands in for the env workers in an update test: random observations, reward 1 in env 0."""

    def __init__(self, n: int, obs_dim: int):
        self.n, self.obs_dim, self.rng = n, obs_dim, np.random.default_rng(0)

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        return self.rng.normal(size=(self.n, self.obs_dim)).astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rew = np.zeros(self.n)
        rew[0] = 1.0
        return self.rng.normal(size=(self.n, self.obs_dim)).astype(np.float32), rew, rew > 0


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _moved(before: list[torch.Tensor], module: torch.nn.Module) -> bool:
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters()))


def test_warm_up_iterations_train_only_the_critics(tmp_path: Path) -> None:
    """During the critic's warm-up the base policy is left alone (its update is skipped, not merely
    detached), and in the first stage-2 iteration the same holds for the adaptor; both then learn."""
    from d3p_training.rl.rollout import collect
    from d3p_training.rl.trainer import StageState, Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    cfg = preset("lift", n_envs=2, env_workers=1, episodes_per_iteration=1, horizon=16, update_epochs=2, critic_warmup_iterations=1,
                 batch_size=32, adaptor_batch_size=32, batch_reference_chunk_steps=None, threads=1)  # fmt: skip
    tr = Trainer(cfg, base, tmp_path / "out")
    envs = _FakeEnvs(cfg.n_envs, tr.policy.spec.obs_dim)
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)

    ro = collect(envs, tr.policy, cfg, 0, False, tr.adaptor_critic, gen)  # type: ignore[arg-type]
    model, critic = _params(tr.policy.model), _params(tr.critic)
    stats = tr.update(ro, stage=1, epochs=2, rng=rng)
    assert not _moved(model, tr.policy.model) and _moved(critic, tr.critic)
    assert "pg_loss" not in stats and stats["v_loss"] > 0 and stats["minibatch"] == 32

    tr.iteration = 1  # warm-up over; stage 2 starts here, so the adaptor's critic warms up first
    tr.stage = StageState(stage=2, stage2_iteration=1)
    assert tr.policy.adaptor is not None and tr.adaptor_critic is not None
    ro = collect(envs, tr.policy, cfg, 1, True, tr.adaptor_critic, gen)  # type: ignore[arg-type]
    model, adaptor, adaptor_critic = _params(tr.policy.model), _params(tr.policy.adaptor), _params(tr.adaptor_critic)
    stats = tr.update(ro, stage=2, epochs=2, rng=rng)
    assert _moved(model, tr.policy.model) and _moved(adaptor_critic, tr.adaptor_critic)
    assert not _moved(adaptor, tr.policy.adaptor) and "adaptor_pg_loss" not in stats
    assert -1.0 <= stats["stride_adv_corr"] <= 1.0

    tr.iteration = 2
    adaptor = _params(tr.policy.adaptor)
    stats = tr.update(collect(envs, tr.policy, cfg, 2, True, tr.adaptor_critic, gen), stage=2, epochs=2, rng=rng)  # type: ignore[arg-type]
    assert _moved(adaptor, tr.policy.adaptor) and np.isfinite(stats["adaptor_pg_loss"])


def test_a_held_base_stays_as_loaded_while_its_critic_and_the_adaptor_learn(tmp_path: Path) -> None:
    """``train_base=False``: stage 2 trains the critics and the adaptor and leaves the base's weights
    bit for bit as loaded."""
    from d3p_training.rl.rollout import collect
    from d3p_training.rl.trainer import StageState, Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    cfg = preset("lift", n_envs=2, env_workers=1, episodes_per_iteration=1, horizon=16, update_epochs=2, critic_warmup_iterations=0,
                 adaptor_critic_warmup_iterations=0, batch_size=32, adaptor_batch_size=32, batch_reference_chunk_steps=None,
                 threads=1, train_base=False)  # fmt: skip
    tr = Trainer(cfg, base, tmp_path / "out")
    assert tr.policy.adaptor is not None
    envs = _FakeEnvs(cfg.n_envs, tr.policy.spec.obs_dim)
    tr.stage = StageState(stage=2, stage2_iteration=0)
    ro = collect(envs, tr.policy, cfg, 0, True, tr.adaptor_critic, torch.Generator().manual_seed(0))  # type: ignore[arg-type]
    model, critic, adaptor = _params(tr.policy.model), _params(tr.critic), _params(tr.policy.adaptor)
    stats = tr.update(ro, stage=2, epochs=2, rng=np.random.default_rng(0))
    assert not _moved(model, tr.policy.model) and "pg_loss" not in stats
    assert _moved(critic, tr.critic) and _moved(adaptor, tr.policy.adaptor) and np.isfinite(stats["adaptor_pg_loss"])


def test_hold_base_in_stage2_trains_the_base_in_stage1_only(tmp_path: Path) -> None:
    """``hold_base_in_stage2=True``: a stage-1 update moves the base; a stage-2 update leaves it bit for
    bit as it was and trains the adaptor."""
    from d3p_training.rl.rollout import collect
    from d3p_training.rl.trainer import StageState, Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    cfg = preset("lift", n_envs=2, env_workers=1, episodes_per_iteration=1, horizon=16, update_epochs=2, critic_warmup_iterations=0,
                 adaptor_critic_warmup_iterations=0, batch_size=32, adaptor_batch_size=32, batch_reference_chunk_steps=None,
                 threads=1, hold_base_in_stage2=True)  # fmt: skip
    tr = Trainer(cfg, base, tmp_path / "out")
    envs = _FakeEnvs(cfg.n_envs, tr.policy.spec.obs_dim)
    gen = torch.Generator().manual_seed(0)
    ro = collect(envs, tr.policy, cfg, 0, False, tr.adaptor_critic, gen)  # type: ignore[arg-type]
    model = _params(tr.policy.model)
    tr.update(ro, stage=1, epochs=2, rng=np.random.default_rng(0))
    assert _moved(model, tr.policy.model)
    tr.stage = StageState(stage=2, stage2_iteration=0)
    ro = collect(envs, tr.policy, cfg, 0, True, tr.adaptor_critic, gen)  # type: ignore[arg-type]
    model, adaptor = _params(tr.policy.model), _params(tr.policy.adaptor)
    stats = tr.update(ro, stage=2, epochs=2, rng=np.random.default_rng(0))
    assert not _moved(model, tr.policy.model) and "pg_loss" not in stats
    assert _moved(adaptor, tr.policy.adaptor)


@pytest.mark.parametrize("credit", ["episode", "chain"])
def test_adaptor_credit_stops_at_the_chain_or_at_the_episode(tmp_path: Path, credit: str) -> None:
    """With ``adaptor_credit="chain"`` a stride's advantage is independent of the rewards of the
    chains after its own; with "episode" a later chain's reward flows back into it."""
    from d3p_training.rl.rollout import collect
    from d3p_training.rl.trainer import Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    cfg = preset("lift", n_envs=2, env_workers=1, episodes_per_iteration=1, horizon=16, threads=1, adaptor_credit=credit)
    tr = Trainer(cfg, base, tmp_path / "out")
    ro = collect(
        _FakeEnvs(cfg.n_envs, tr.policy.spec.obs_dim), tr.policy, cfg, 0, True, tr.adaptor_critic, torch.Generator().manual_seed(0)
    )  # type: ignore[arg-type]
    env_adv = np.random.default_rng(1).normal(size=ro.rewards.shape)
    first = tr._adaptor_targets(ro, env_adv).adv
    env_adv[-1] += 10.0  # only the last chains' rewards change
    second = tr._adaptor_targets(ro, env_adv).adv
    t = ro.transitions
    earlier = (t.step < ro.rewards.shape[0] - 1).numpy()
    changed = ~np.isclose(first.numpy(), second.numpy())
    assert changed[~earlier].all()
    assert (not changed[earlier].any()) if credit == "chain" else changed[earlier & (t.step == ro.rewards.shape[0] - 2).numpy()].all()
    with pytest.raises(ValueError, match="adaptor_credit"):
        preset("lift", adaptor_credit="sequence")


def test_resume_state_round_trips_an_optimiser_and_refuses_a_mixed_save(tmp_path: Path) -> None:
    from d3p_training.resume import REST, TENSORS, load_state, save_state

    net = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    gen = torch.Generator().manual_seed(5)
    state = {
        "model": net.state_dict(),
        "opt": opt.state_dict(),
        "gen": gen.get_state(),
        "stage": {"stage": 2, "switches": []},
        "x": [1.5, None],
    }
    save_state(tmp_path, state)
    back = load_state(tmp_path)
    assert back is not None and back["stage"] == {"stage": 2, "switches": []} and back["x"] == [1.5, None]
    torch.testing.assert_close(back["model"]["weight"], net.weight.detach())
    opt2 = torch.optim.AdamW(torch.nn.Linear(3, 2).parameters(), lr=1e-3)
    opt2.load_state_dict(back["opt"])  # per-parameter state under int keys, as torch wants it
    torch.testing.assert_close(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    assert torch.equal(torch.Generator().set_state(back["gen"]).get_state(), gen.get_state())
    assert not list(tmp_path.glob("*.tmp"))
    # A save interrupted between its two files: the pair is refused, never mixed.
    first = (tmp_path / REST).read_text()
    save_state(tmp_path, state)
    (tmp_path / REST).write_text(first)
    with pytest.raises(ValueError, match="different saves"):
        load_state(tmp_path)
    (tmp_path / TENSORS).unlink()
    with pytest.raises(ValueError, match="incomplete"):
        load_state(tmp_path)
    assert load_state(tmp_path / "none") is None


def test_training_into_a_finished_run_is_refused_and_keeps_its_weights(tmp_path: Path) -> None:
    """A finished run keeps its weights and manifest but not its resume state; a fresh start there
    would overwrite it (a pipeline rerun after the resume state left the tree), so it is refused."""
    from d3p_training.resume import ResumeMismatchError, restore_rl_state

    done = make_checkpoint(tmp_path / "finished", adaptor=True)
    before = {f.name: f.read_bytes() for f in done.iterdir() if f.is_file()}
    policy = load_checkpoint(done)
    with pytest.raises(ResumeMismatchError, match="no resume state.*Use a new --out"):
        restore_rl_state(done, preset("lift"), policy, {})
    assert {f.name: f.read_bytes() for f in done.iterdir() if f.is_file()} == before
    assert restore_rl_state(tmp_path / "fresh", preset("lift"), policy, {}) is None


@pytest.mark.slow
def test_a_run_resumes_from_its_committed_files_in_a_fresh_clone(tmp_path: Path) -> None:
    """Only what git keeps (no tb/, nothing else of the machine that trained) moves to a new
    place, and the run continues there from its last save, every iteration logged once."""
    import shutil

    from d3p_training.rl.trainer import Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    cfg = preset("lift", iterations=2, n_envs=2, env_workers=2, horizon=8, critic_warmup_iterations=1, zeta1=-1.0,
                 batch_size=64, adaptor_batch_size=64, batch_reference_chunk_steps=None, threads=1, save_every=1)  # fmt: skip
    first = tmp_path / "machine-a"
    Trainer(cfg, base, first).run()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set(EventAccumulator(str(first / "tb")).Reload().Tags()["scalars"])
    assert {"losses/policy_loss", "losses/value_loss", "losses/explained_variance", "charts/episodic_return", "charts/SPS"} <= tags
    ev = log_column(first / "log.csv", "explained_variance", float)
    assert len(ev) == 2 and all(x <= 1.0 for x in ev)
    clone = tmp_path / "clone"
    clone.mkdir()
    for f in first.iterdir():
        if f.is_file():
            shutil.copy(f, clone / f.name)
    assert (clone / "resume.safetensors").stat().st_size < 20e6
    result = Trainer(RLConfig.from_dict({**cfg.to_dict(), "iterations": 3}), base, clone).run()
    assert result["resumed"] and result["iterations"] == 3 and result["stage"] == 2
    iters = log_column(clone / "log.csv", "iteration")
    assert iters == [0, 1, 2]


@pytest.mark.slow
def test_a_resumed_run_is_the_uninterrupted_run_bit_for_bit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two iterations, a stop, and a third give the weights three in a row give. The resume state
    does not hold the weights a second time: a resumed trainer takes the base network and adaptor
    from the checkpoint it names. A save cut short after the resume state was written (the staged
    checkpoint not yet moved into place) is finished on resume; a resume state naming other
    weights than the checkpoint's is refused, not mixed."""
    from safetensors import safe_open

    from d3p_training import resume as resume_mod
    from d3p_training.resume import NEXT_DIR
    from d3p_training.rl.trainer import Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    cfg = preset("lift", iterations=3, n_envs=2, env_workers=1, horizon=8, critic_warmup_iterations=1, zeta1=-1.0,
                 batch_size=64, adaptor_batch_size=64, batch_reference_chunk_steps=None, threads=1, save_every=1)  # fmt: skip
    straight = tmp_path / "straight"
    Trainer(cfg, base, straight).run()
    out = tmp_path / "run"
    Trainer(RLConfig.from_dict({**cfg.to_dict(), "iterations": 2}), base, out).run()
    with safe_open(str(out / "resume.safetensors"), "pt") as f:
        assert not [k for k in f.keys() if k.startswith(("/model/", "/adaptor/"))], "weights stored twice"
    assert json.loads((out / "resume.json").read_text())["state"]["weights_sha256"] == read_manifest(out)["weights"]["sha256"]
    fresh = Trainer(cfg, base, out)
    assert fresh._resume() and fresh.iteration == 2
    saved = load_checkpoint(out)
    for mine, theirs in ((fresh.policy.model, saved.model), (fresh.policy.adaptor, saved.adaptor)):
        assert mine is not None and theirs is not None
        for (k, a), b in zip(mine.state_dict().items(), theirs.state_dict().values(), strict=True):
            assert torch.equal(a, b), k

    # The third iteration's save stops after its resume state is written.
    monkeypatch.setattr(resume_mod, "finish_staged_move", lambda out: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, base, out).run()
    monkeypatch.undo()
    staged = read_manifest(out / NEXT_DIR)["weights"]["sha256"]
    assert json.loads((out / "resume.json").read_text())["state"]["iteration"] == 3
    assert read_manifest(out)["provenance"]["iterations"] == 2  # the checkpoint in place is one save behind
    assert Trainer(cfg, base, out).run() == {"iterations": 3, "resumed": True, "stage": 2, "stopped": None}  # only finishes the save
    assert not (out / NEXT_DIR).exists()
    assert read_manifest(out)["weights"]["sha256"] == staged and read_manifest(out)["provenance"]["iterations"] == 3
    assert staged == read_manifest(straight)["weights"]["sha256"]  # the same weights as the run without a stop
    # The manifest names both processes that trained it (the one that only finished a save did not train).
    assert [x["from_iteration"] for x in read_manifest(out)["provenance"]["sittings"]] == [0, 2]
    assert [x["from_iteration"] for x in read_manifest(straight)["provenance"]["sittings"]] == [0]

    def logged(run: Path) -> list[dict[str, str]]:  # every column but the timings
        with open(run / "log.csv", newline="") as f:
            return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in csv.DictReader(f)]

    assert len(logged(out)) == 3 and logged(out) == logged(straight)
    assert b"\r" not in (out / "log.csv").read_bytes()  # the resumed log has one line ending throughout
    state = json.loads((out / "resume.json").read_text())
    # A state saved before sittings were kept: the manifest's revision stands for the sittings before.
    legacy = {**state, "state": {k: v for k, v in state["state"].items() if k != "sittings"}}
    (out / "resume.json").write_text(json.dumps(legacy))
    older = Trainer(RLConfig.from_dict({**cfg.to_dict(), "iterations": 4}), base, out)
    assert older._resume() and older.sittings == [
        {"from_iteration": None, "until_iteration": 3, "git_revision": read_manifest(out)["provenance"]["git_revision"], "started": None}
    ]
    state["state"]["weights_sha256"] = "0" * 64
    (out / "resume.json").write_text(json.dumps(state))
    with pytest.raises(ValueError, match="different saves"):
        Trainer(RLConfig.from_dict({**cfg.to_dict(), "iterations": 4}), base, out).run()


@pytest.mark.slow
def test_evaluation_during_training_is_logged_and_changes_no_training(tmp_path: Path) -> None:
    """Every eval_every iterations the log gets the served policy's (η = 0) success, return and
    NFE; those episodes draw from no training stream, so the weights are those of a run without
    them. A log begun before the eval columns existed is carried over when the run resumes."""
    from d3p_training.rl.trainer import Trainer

    base = make_checkpoint(tmp_path / "base", adaptor=False)
    common = dict(iterations=3, n_envs=2, env_workers=1, horizon=8, critic_warmup_iterations=1, zeta1=-1.0, batch_size=64,
                  adaptor_batch_size=64, batch_reference_chunk_steps=None, threads=1, save_every=1)  # fmt: skip
    with_eval, without = tmp_path / "with", tmp_path / "without"
    Trainer(preset("lift", eval_every=2, eval_episodes_per_env=1, **common), base, with_eval).run()
    Trainer(preset("lift", eval_every=None, **common), base, without).run()
    assert read_manifest(with_eval)["weights"]["sha256"] == read_manifest(without)["weights"]["sha256"]
    rows = list(csv.DictReader((with_eval / "log.csv").open(newline="")))
    assert [r["eval_success_rate"] != "" for r in rows] == [True, False, True]  # iterations 0 and 2
    for r in (rows[0], rows[2]):
        assert 0.0 <= float(r["eval_success_rate"]) <= 1.0 and float(r["eval_s"]) > 0
    assert float(rows[0]["eval_nfe_mean"]) == 10.0  # stage 1 at iteration 0: c fixed steps
    assert float(rows[2]["eval_nfe_mean"]) <= 10.0 and rows[2]["stage"] == "2"  # the adaptor's mean stride
    assert all(r["eval_s"] == "" for r in list(csv.DictReader((without / "log.csv").open(newline=""))))

    # A log written before the eval columns: resuming rewrites it under today's header, values kept.
    old_fields = [f for f in LOG_FIELDS if not f.startswith("eval_")]
    with open(without / "log.csv", newline="") as f:
        old_rows = [{k: r[k] for k in old_fields} for r in csv.DictReader(f)]
    with open(without / "log.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=old_fields, lineterminator="\n")
        w.writeheader()
        w.writerows(old_rows)
    Trainer(preset("lift", eval_every=None, **{**common, "iterations": 4}), base, without).run()
    with open(without / "log.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == LOG_FIELDS
        resumed = list(reader)
    assert [int(r["iteration"]) for r in resumed] == [0, 1, 2, 3]
    assert [{k: r[k] for k in old_fields} for r in resumed[:3]] == old_rows
    # A log with a column this version does not write is refused, not cut.
    from d3p_training.resume import upgrade_log_header

    (tmp_path / "odd.csv").write_text("iteration,mystery\n0,1\n")
    with pytest.raises(ValueError, match="mystery"):
        upgrade_log_header(tmp_path / "odd.csv", LOG_FIELDS)
    assert (tmp_path / "odd.csv").read_text() == "iteration,mystery\n0,1\n"
