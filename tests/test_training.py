"""End to end on robosuite: experts, datasets, a tiny BC run (with resume) and evaluate."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import last_logged, log_column, quat_matrix, wait_for

from d3p_policy import load_checkpoint, read_manifest
from d3p_sim import OBS_KEYS, TASKS, TaskEnv, make_env
from d3p_training.bc import BCConfig, train_bc
from d3p_training.cli import main as cli_main
from d3p_training.collect import rollout_expert
from d3p_training.data import DatasetError, read_dataset, write_dataset
from d3p_training.distill import DistillConfig, distill, lr_at
from d3p_training.evaluate import EvalConfig, OutputFolderError, evaluate
from d3p_training.experts import ExpertConfig, SquareExpert
from d3p_training.resume import ResumeMismatchError


@pytest.fixture(scope="module")
def lift_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three real Lift expert demonstrations (with noise), written in robomimic layout."""
    env = TaskEnv("lift")
    episodes = []
    for seed in range(3):
        ep, ok, _, _ = rollout_expert(env, seed, ExpertConfig(action_noise=0.1, jitter=0.01), post_success_steps=5)
        assert ok
        episodes.append(ep)
    path = tmp_path_factory.mktemp("data") / "lift.hdf5"
    write_dataset(path, episodes, env.env_args())
    env.close()
    return path


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_succeeds_on_a_seeded_episode(task: str) -> None:
    env = make_env(task)
    ep, ok, _, _ = rollout_expert(env, seed=3, config=ExpertConfig(), post_success_steps=0)
    assert ok, f"{task} expert failed on seed 3"
    assert ep.flat_obs(TASKS[task].obs_keys).shape == (len(ep), TASKS[task].obs_dim)
    assert ep.actions.shape == (len(ep), TASKS[task].action_dim)
    assert np.all(np.abs(ep.actions) <= 1.0)
    assert ep.rewards[-1] == 1.0  # the last recorded step is in success
    env.close()


def test_square_expert_recovers_from_an_executed_fault() -> None:
    """With a fault in every episode the gripper opens while the nut is lifted; the expert notices
    the nut is gone, picks it up again and still inserts it. The recorded labels are its clean
    commands: the gripper is never recorded as opening while the nut is held in the lift."""
    env = TaskEnv("square")
    ep, ok, recoveries, _ = rollout_expert(
        env, seed=5000, config=ExpertConfig(action_noise=0.1, jitter=0.01, fault_rate=1.0), post_success_steps=0
    )
    env.close()
    assert ok, "the Square expert did not recover from its fault on seed 5000"
    assert recoveries and recoveries[0].startswith("nut lost"), recoveries
    # Two separate closings of the gripper in the labels: the first grasp and the one after the fault.
    closing = np.flatnonzero((ep.actions[1:, 6] > 0) & (ep.actions[:-1, 6] < 0))
    assert len(closing) >= 2, closing


def test_square_expert_turns_back_from_a_wrong_way_turn() -> None:
    """With a turn fault in every episode the wrist first turns toward the other grasp (executed
    only); the expert turns it back, grasps and inserts. The labels never turn the wrong way."""
    from d3p_training.experts import _yaw_of

    env = TaskEnv("square")
    ep, ok, recoveries, _ = rollout_expert(env, seed=5001, config=ExpertConfig(turn_fault_rate=1.0), post_success_steps=0)
    env.close()
    assert ok and "wrist turned toward the other grasp" in recoveries, recoveries
    quat = ep.obs["robot0_eef_quat"]  # (x, y, z, w)
    yaw = np.unwrap([_yaw_of(quat_matrix(q)) for q in quat[:80]])
    turned_to = yaw[60] - yaw[0]  # where the wrist ended up turning, by the end of the orientation
    wrong = np.sign(yaw[1:15] - yaw[0]) == -np.sign(turned_to)
    assert abs(turned_to) > 0.3 and wrong.sum() >= 5, (yaw[:20], turned_to)
    # The recorded rotation commands (about z) point the right way from the first step on.
    assert np.all(np.sign(ep.actions[:10, 5]) == np.sign(turned_to)), ep.actions[:10, 5]


def test_human_square_expert_turns_back_from_a_wrong_way_turn() -> None:
    """Style "human" draws the wrong turn's direction too (its wrist turns past pi, so the grasp pi
    away may lie either way round). On seed 5007 it first turns up, away from the rule's grasp
    below; the labels turn down from the first step, and the expert grasps and inserts."""
    from d3p_training.experts import _yaw_of

    env = TaskEnv("square")
    cfg = ExpertConfig(style="human", idle="executed", grasp_yaw="current", turn_fault_rate=1.0)
    ep, ok, recoveries, strategy = rollout_expert(env, seed=5007, config=cfg, post_success_steps=0)
    env.close()
    assert ok and "wrist turned toward the other grasp" in recoveries, recoveries
    assert strategy["grasp"] == "rule", strategy
    yaw = np.unwrap([_yaw_of(quat_matrix(q)) for q in ep.obs["robot0_eef_quat"][:80]])
    turned_to = yaw[60] - yaw[0]
    assert turned_to < -0.3 and yaw[:20].max() - yaw[0] > 0.2, np.round(yaw[:20] - yaw[0], 2)
    assert np.all(ep.actions[:10, 5] < 0), ep.actions[:10, 5]


def test_square_grasp_yaw_choices() -> None:
    """Both rules grip the handle (nut yaw + pi/2, mod pi). "current" always stays inside the
    wrist's reachable range and, where both grasps are reachable, keeps the one the wrist is
    turned to; "home" takes the one nearer the home yaw, even just past the range's end."""
    home, current = SquareExpert(ExpertConfig()), SquareExpert(ExpertConfig(grasp_yaw="current"))
    lo, hi = SquareExpert.yaw_range
    for nut_yaw in np.linspace(-math.pi, math.pi, 721):
        for gripper_yaw in (lo, 0.5, 1.55, 2.6, hi):
            g = current._grasp_yaw(float(nut_yaw), gripper_yaw)
            assert lo <= g <= hi, (nut_yaw, gripper_yaw, g)
            assert abs(math.remainder(g - nut_yaw - math.pi / 2, math.pi)) < 1e-9
            assert abs(math.remainder(home._grasp_yaw(float(nut_yaw), gripper_yaw) - g, math.pi)) < 1e-9
    both = -0.3  # a grasp yaw with its partner (2.84) also in range
    nut_yaw = both - math.pi / 2
    assert current._grasp_yaw(nut_yaw, 0.0) == pytest.approx(both)
    assert current._grasp_yaw(nut_yaw, 2.5) == pytest.approx(both + math.pi)
    assert home._grasp_yaw(1.45, 1.55) > hi  # the range the "home" rule overlooks
    with pytest.raises(ValueError, match="grasp_yaw"):
        ExpertConfig(grasp_yaw="nearest")


@pytest.mark.parametrize("bad", [{"fault_rate": 1.5}, {"fault_rate": -0.1}, {"action_noise": -1.0}])
def test_expert_config_rejects_out_of_range_values(bad: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        ExpertConfig(**bad)


def test_reset_seed_fixes_initial_state() -> None:
    env = TaskEnv("lift")
    a = env.reset(seed=11)
    env.reset(seed=12)
    b = env.reset(seed=11)
    np.testing.assert_allclose(a[:3], b[:3], atol=1e-6)  # cube position
    # A second environment (as another worker process builds it) has the same cube, so the same
    # episode seed gives the same first observation whichever environment runs it.
    other = TaskEnv("lift")
    np.testing.assert_array_equal(other.raw.sim.model.geom_size, env.raw.sim.model.geom_size)
    np.testing.assert_array_equal(other.reset(seed=11), a)
    other.close()
    env.close()


def test_dataset_round_trip_and_errors(lift_dataset: Path, tmp_path: Path) -> None:
    episodes, env_args = read_dataset(lift_dataset, OBS_KEYS)
    assert len(episodes) == 3 and env_args["env_name"] == "Lift"
    assert episodes[0].flat_obs(OBS_KEYS).shape[1] == 19
    with pytest.raises(DatasetError, match="no key 'robot0_joint_pos'"):
        read_dataset(lift_dataset, [*OBS_KEYS, "robot0_joint_pos"])
    broken = tmp_path / "broken.hdf5"
    with h5py.File(broken, "w") as f:
        f.create_group("data/demo_0/obs")
    with pytest.raises(DatasetError, match="'data/demo_0' has no 'actions'"):
        read_dataset(broken, OBS_KEYS)
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("other")
    with pytest.raises(DatasetError, match="no 'data' group"):
        read_dataset(tmp_path / "empty.hdf5", OBS_KEYS)
    with pytest.raises(DatasetError, match="does not exist"):
        read_dataset(tmp_path / "missing.hdf5", OBS_KEYS)


def test_reads_robomimic_style_file(tmp_path: Path) -> None:
    # robomimic's own files carry next_obs, an extra 'mask' group and other obs keys: all ignored.
    path = tmp_path / "robomimic.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("data")
        g.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        f.create_group("mask")
        for i in (0, 1, 10):
            d = g.create_group(f"demo_{i}")
            d.attrs["num_samples"] = 5
            d.create_dataset("actions", data=np.zeros((5, 7)))
            d.create_dataset("rewards", data=np.zeros(5))
            d.create_dataset("dones", data=np.zeros(5))
            d.create_dataset("states", data=np.zeros((5, 32)))
            for k, n in (
                ("object", 10),
                ("robot0_eef_pos", 3),
                ("robot0_eef_quat", 4),
                ("robot0_gripper_qpos", 2),
                ("robot0_joint_pos", 7),
            ):
                d.create_dataset(f"obs/{k}", data=np.full((5, n), i, dtype=np.float64))
                d.create_dataset(f"next_obs/{k}", data=np.zeros((5, n)))
    episodes, _ = read_dataset(path, OBS_KEYS)
    assert [int(e.obs["object"][0, 0]) for e in episodes] == [0, 1, 10]  # numeric demo order


def test_tiny_bc_decreases_loss_writes_checkpoint_and_resumes(lift_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "bc"
    cfg = BCConfig(
        dataset=lift_dataset,
        out=out,
        task="lift",
        iterations=300,
        batch_size=64,
        hidden_dim=128,
        lr=1e-3,
        checkpoint_every=150,
        log_every=25,
        ema_start=50,
        command=["test"],
    )
    train_bc(cfg)
    losses = log_column(out / "log.csv", "loss", float)
    assert losses[-1] < 0.6 * losses[0], losses
    policy = load_checkpoint(out)
    manifest = read_manifest(out)
    assert manifest["provenance"]["iterations"] == 300 and manifest["provenance"]["command"] == "test"
    actions, chain = policy.sample(np.zeros((2, 19), np.float32), "fixed:5")
    assert actions.shape == (2, 4, 7) and chain.nfe.tolist() == [5, 5]
    # Resume: asking for more iterations continues from the saved state rather than restarting.
    cfg.iterations = 400
    train_bc(cfg)
    iters = log_column(out / "log.csv", "iteration")
    assert iters == sorted(iters) and iters[-1] == 400 and len(iters) == len(set(iters))
    assert read_manifest(out)["provenance"]["iterations"] == 400


def test_bc_resumes_only_the_run_it_saved(lift_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The same demonstrations at another path resume; other demonstrations or another batch size
    are refused, naming what differs (on the command line: one line, exit status 2)."""
    out = tmp_path / "bc"
    cfg = BCConfig(
        dataset=lift_dataset, out=out, task="lift", iterations=40, batch_size=16, hidden_dim=32, checkpoint_every=20, log_every=10
    )
    train_bc(cfg)
    moved = tmp_path / "again.hdf5"
    moved.write_bytes(lift_dataset.read_bytes())
    train_bc(replace(cfg, dataset=moved, iterations=60))
    assert read_manifest(out)["provenance"]["iterations"] == 60
    fewer = tmp_path / "fewer.hdf5"
    fewer.write_bytes(lift_dataset.read_bytes())
    with h5py.File(fewer, "a") as f:
        del f["data/demo_2"]
    with pytest.raises(ResumeMismatchError, match="data_sha256.*rerun with the data and options it was started with"):
        train_bc(replace(cfg, dataset=fewer, iterations=80))
    with pytest.raises(ResumeMismatchError, match="batch_size: saved 16, now 32"):
        train_bc(replace(cfg, batch_size=32, iterations=80))
    assert read_manifest(out)["provenance"]["iterations"] == 60  # nothing was overwritten
    argv = ["bc", "--task", "lift", "--dataset", str(fewer), "--out", str(out), "--iterations", "80", "--batch-size", "16"]
    argv += ["--hidden-dim", "32", "--checkpoint-every", "20", "--log-every", "10"]
    capsys.readouterr()
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("d3p-train bc: ") and "data_sha256" in err and err.count("\n") == 1, err


def test_distillation_lowers_its_loss_ships_a_cp_checkpoint_and_resumes(lift_dataset: Path, tmp_path: Path) -> None:
    teacher = tmp_path / "bc"
    train_bc(BCConfig(dataset=lift_dataset, out=teacher, task="lift", iterations=150, batch_size=64, hidden_dim=64, lr=1e-3, ema_start=50))
    out = tmp_path / "cp"
    cfg = DistillConfig(
        teacher=teacher, dataset=lift_dataset, out=out, iterations=120, batch_size=64, lr=1e-3, warmup=5, log_every=10,
        checkpoint_every=60, ema_decay=0.9, command=["test"],
    )  # fmt: skip
    distill(cfg)
    losses = log_column(out / "log.csv", "loss", float)
    assert losses[-1] < 0.8 * losses[0], losses
    manifest = read_manifest(out)
    assert manifest["network"]["consistency"] is True and manifest["provenance"]["iterations"] == 120
    assert manifest["provenance"]["teacher"]["sha256"] == read_manifest(teacher)["weights"]["sha256"]
    policy = load_checkpoint(out)
    actions, chain = policy.sample(np.zeros((2, 19), np.float32), "cp:1")
    assert actions.shape == (2, 4, 7) and chain.nfe.tolist() == [1, 1] and chain.levels[0] == [10, 0]
    cfg.iterations = 150  # resume: continues from the saved state
    distill(cfg)
    iters = log_column(out / "log.csv", "iteration")
    assert iters == sorted(iters) and iters[-1] == 150 and len(iters) == len(set(iters))
    result = evaluate(EvalConfig(checkpoint=out, out=tmp_path / "eval", samplers=["cp:1", "cp:3"], episodes=1, workers=1, horizon=8))
    assert result["samplers"]["cp:1"]["nfe_mean"] == 1 and result["samplers"]["cp:3"]["nfe_mean"] == 3
    with pytest.raises(ValueError, match="consistency student"):
        distill(DistillConfig(teacher=out, dataset=lift_dataset, out=tmp_path / "cp2", iterations=1))
    # Falcon runs on the teacher, one stream per episode: the first chunk is the full chain
    falcon = evaluate(EvalConfig(checkpoint=teacher, out=tmp_path / "falcon", samplers=["falcon:0.05"], episodes=2, workers=1, horizon=12))
    rows = [json.loads(x) for x in (tmp_path / "falcon" / "episodes-falcon0.05.jsonl").read_text().splitlines()]
    assert falcon["samplers"]["falcon:0.05"]["episodes"] == 2 and all(r["nfe"][0] == 10 and len(r["nfe"]) == 3 for r in rows)
    assert all(2 <= n <= 11 for r in rows for n in r["nfe"][1:])


def test_distillation_schedule_warms_up_then_anneals_and_restarts() -> None:
    cfg = DistillConfig(teacher=Path("t"), dataset=Path("d"), out=Path("o"), iterations=1000, lr=1e-4, lr_min=1e-5, warmup=100, cycle=500)
    assert lr_at(cfg, 0) == pytest.approx(1e-5) and lr_at(cfg, 50) == pytest.approx(5.5e-5) and lr_at(cfg, 100) == pytest.approx(1e-4)
    assert lr_at(cfg, 300) == pytest.approx(5.5e-5)  # half way down the cosine
    assert lr_at(cfg, 499) == pytest.approx(1e-5, rel=1e-3) and lr_at(cfg, 500) == pytest.approx(1e-5)  # restart: warm-up again
    assert lr_at(cfg, 600) == pytest.approx(1e-4)
    with pytest.raises(ValueError, match="lr_min"):
        DistillConfig(teacher=Path("t"), dataset=Path("d"), out=Path("o"), lr=1e-5, lr_min=1e-4)


def test_evaluate_two_short_episodes(lift_dataset: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "bc"
    train_bc(
        BCConfig(
            dataset=lift_dataset, out=ckpt, task="lift", iterations=20, batch_size=32, hidden_dim=32, checkpoint_every=1000, ema_start=10
        )
    )
    out = tmp_path / "eval"
    result = evaluate(EvalConfig(checkpoint=ckpt, out=out, samplers=["fixed:3", "fixed:1"], episodes=2, workers=1, horizon=12))
    for name, k in (("fixed:3", 3), ("fixed:1", 1)):
        s = result["samplers"][name]
        assert s["episodes"] == 2
        assert s["nfe_mean"] == k
        rows = [json.loads(x) for x in (out / f"episodes-{name.replace(':', '')}.jsonl").read_text().splitlines()]
        assert {r["seed"] for r in rows} == {100_000, 100_001}
        assert all(r["chunks"] == 3 for r in rows)  # 12 steps / Ta = 4
    assert (out / "plot.png").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["checkpoint_sha256"] == read_manifest(ckpt)["weights"]["sha256"]
    # Rerunning a finished evaluation runs nothing and leaves its summary (wall times included) as it was.
    written = (out / "summary.json").read_bytes()
    again = evaluate(EvalConfig(checkpoint=ckpt, out=out, samplers=["fixed:3", "fixed:1"], episodes=2, workers=1, horizon=12))
    assert (out / "summary.json").read_bytes() == written and again == summary
    # Asking for one more episode runs only that one and adds its time to the total.
    more = evaluate(EvalConfig(checkpoint=ckpt, out=out, samplers=["fixed:3"], episodes=3, workers=1, horizon=12))
    assert more["samplers"]["fixed:3"]["episodes"] == 3 and more["wall_time_s_total"] >= summary["wall_time_s_total"]
    assert len((out / "episodes-fixed3.jsonl").read_text().splitlines()) == 3
    assert more["episodes_this_run"] == 1
    # An interrupted run leaves episodes and no summary: resumed, the total is unknown, not guessed.
    (out / "summary.json").unlink()
    resumed = evaluate(EvalConfig(checkpoint=ckpt, out=out, samplers=["fixed:3"], episodes=4, workers=1, horizon=12))
    assert resumed["episodes_this_run"] == 1 and resumed["wall_time_s_total"] is None
    assert resumed["samplers"]["fixed:3"]["episodes"] == 4
    # Another folder takes these episodes instead of running them, and runs only the seed they lack;
    # that one is the episode this folder would have run (an episode is a function of its seed).
    other = tmp_path / "copy"
    copy = evaluate(EvalConfig(checkpoint=ckpt, out=other, samplers=["fixed:3"], episodes=5, workers=1, horizon=12, episodes_from=out))
    assert copy["episodes_copied"] == {"from": str(out), "episodes": 4} and copy["episodes_this_run"] == 1
    theirs = {r["seed"]: r for r in map(json.loads, (out / "episodes-fixed3.jsonl").read_text().splitlines())}
    mine = {r["seed"]: r for r in map(json.loads, (other / "episodes-fixed3.jsonl").read_text().splitlines())}
    assert sorted(mine) == list(range(100_000, 100_005)) and all(mine[k] == theirs[k] for k in theirs)
    fifth = evaluate(EvalConfig(checkpoint=ckpt, out=out, samplers=["fixed:3"], episodes=5, workers=1, horizon=12))
    ran = json.loads((out / "episodes-fixed3.jsonl").read_text().splitlines()[-1])
    assert fifth["episodes_this_run"] == 1 and {k: v for k, v in ran.items() if not k.endswith("_s")} == {
        k: v for k, v in mine[100_004].items() if not k.endswith("_s")
    }
    with pytest.raises(OutputFolderError, match="not of these weights at this horizon"):
        evaluate(EvalConfig(checkpoint=ckpt, out=tmp_path / "h", samplers=["fixed:3"], episodes=2, workers=1, horizon=8, episodes_from=out))


def test_bc_records_the_revision_it_started_from(lift_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A commit made while a run trains is not the code it ran: the manifest names the start's."""
    import d3p_training.bc as bc
    import d3p_training.provenance as prov

    monkeypatch.setattr(bc, "git_revision", lambda: "rev-at-start")
    monkeypatch.setattr(prov, "git_revision", lambda: "rev-at-save")
    ckpt = tmp_path / "bc"
    train_bc(BCConfig(dataset=lift_dataset, out=ckpt, task="lift", iterations=2, batch_size=8, hidden_dim=16))
    assert read_manifest(ckpt)["provenance"]["git_revision"] == "rev-at-start"


def test_evaluate_refuses_d3p_without_adaptor(lift_dataset: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "bc"
    train_bc(BCConfig(dataset=lift_dataset, out=ckpt, task="lift", iterations=2, batch_size=8, hidden_dim=16))
    with pytest.raises(ValueError, match="needs a checkpoint with an adaptor"):
        evaluate(EvalConfig(checkpoint=ckpt, out=tmp_path / "e", samplers=["d3p"], episodes=1))
    with pytest.raises(ValueError, match="sampler must be"):
        evaluate(EvalConfig(checkpoint=ckpt, out=tmp_path / "e", samplers=["ddim:3"], episodes=1))


def test_cli_help_documents_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    for sub in ("collect", "check-expert", "bc", "evaluate", "rl", "trace"):
        with pytest.raises(SystemExit) as e:
            cli_main([sub, "--help"])
        assert e.value.code == 0
        text = capsys.readouterr().out
        assert "--task" in text or "--checkpoint" in text


@pytest.mark.slow
def test_bc_killed_mid_run_resumes_from_last_checkpoint(lift_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "bc"
    args = [sys.executable, "-m", "d3p_training.cli", "bc", "--task", "lift", "--dataset", str(lift_dataset), "--out", str(out)]
    args += ["--batch-size", "16", "--hidden-dim", "32", "--checkpoint-every", "100", "--log-every", "10", "--ema-start", "10"]
    proc = subprocess.Popen([*args, "--iterations", "1000000"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            if (out / "resume.json").exists() and read_manifest(out)["provenance"]["iterations"] >= 200:
                break
            time.sleep(0.2)
        else:
            pytest.fail("no checkpoint at 200 iterations within 120 s")
        # Let it log past its last checkpoint before it dies, so the resume must drop those rows.
        saved_at = read_manifest(out)["provenance"]["iterations"]
        wait_for(lambda: last_logged(out / "log.csv") > saved_at + 10, timeout=60, what="log rows past the checkpoint")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    saved = read_manifest(out)["provenance"]["iterations"]
    done = subprocess.run([*args, "--iterations", str(saved + 30)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming from iteration {saved}" in done.stdout
    iters = log_column(out / "log.csv", "iteration")
    assert iters == sorted(set(iters)) and iters[-1] == saved + 30  # no row from the lost stretch survives
    assert b"\r" not in (out / "log.csv").read_bytes()  # rows kept and rows appended end alike
    assert read_manifest(out)["provenance"]["iterations"] == saved + 30


def test_training_and_the_tasks_do_not_depend_on_the_client() -> None:
    """The dependency rule of docs/design.md: every module of d3p_training, and d3p_sim, imports
    without loading d3p_client (or grpc); d3p_sim also loads no torch."""
    import pkgutil
    import subprocess
    import sys

    import d3p_training

    modules = [m.name for m in pkgutil.walk_packages(d3p_training.__path__, "d3p_training.")]
    code = (
        "import importlib, sys\n"
        "import d3p_sim\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('torch', 'd3p_client', 'grpc')], 'd3p_sim'\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('d3p_client', 'grpc'))\n"
        "assert not bad, bad[:5]\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "d3p_training.rl.trainer" in modules and "d3p_training.rl.ray_envs" in modules  # the walk reached the subpackage


def test_one_episode_loop_executes_chunks_to_the_horizon() -> None:
    """d3p_sim.run_episode: chunks asked at t = 0, 4, 8, …; the last one cut at the horizon; the
    per-chunk hook's fields kept in each record; the return counts steps in success."""
    from d3p_sim import Chunk, run_episode

    env = TaskEnv("lift")
    seen: list[tuple[int, bool]] = []

    def act(obs: np.ndarray) -> Chunk:
        assert obs.shape == (19,)
        return Chunk(np.zeros((4, 7)), nfe=3, levels=[10, 5, 1, 0])

    def hook(t: int, obs: np.ndarray, solved: bool) -> dict:
        seen.append((t, solved))
        return {"mark": t * 2}

    try:
        ep = run_episode(env, act, seed=7, horizon=10, on_chunk=hook)
    finally:
        env.close()
    assert ep.steps == 10 and [c["t"] for c in ep.chunks] == [0, 4, 8]
    assert [c["mark"] for c in ep.chunks] == [0, 8, 16] and all(c["nfe"] == 3 and c["levels"] == [10, 5, 1, 0] for c in ep.chunks)
    assert [t for t, _ in seen] == [0, 4, 8] and not ep.success and ep.total_return == 0.0 and ep.first_success_step is None


def test_the_nfe_trace_labels_every_chunk(tiny_checkpoint: Path) -> None:
    from d3p_training.trace import PHASES, trace_episode

    tr = trace_episode(tiny_checkpoint, "d3p", seed=100_000, horizon=12)
    assert [c["t"] for c in tr["chunks"]] == [0, 4, 8]
    assert all(c["phase"] in PHASES and 1 <= c["nfe"] <= 10 and c["levels"][0] == 10 and c["levels"][-1] == 0 for c in tr["chunks"])
    assert tr["success"] == (tr["first_success_step"] is not None) and set(tr["nfe_by_phase"]) <= set(PHASES)
    assert tr["nfe_mean"] == pytest.approx(np.mean([c["nfe"] for c in tr["chunks"]]))


def test_rank_correlation_hand_values() -> None:
    from d3p_training.criticality import rank_correlation

    assert rank_correlation(np.array([1, 2, 3, 4]), np.array([10, 20, 30, 40])) == pytest.approx(1.0)
    assert rank_correlation(np.array([1, 2, 3, 4]), np.array([4, 3, 2, 1])) == pytest.approx(-1.0)
    assert rank_correlation(np.array([1, 2, 3, 4]), np.array([1, 5, 2, 3])) == pytest.approx(0.4)  # ranks 0,3,1,2
    assert rank_correlation(np.array([1, 1, 2, 2]), np.array([1, 2, 3, 4])) == pytest.approx(
        np.corrcoef([0.5, 0.5, 2.5, 2.5], [0, 1, 2, 3])[0, 1]
    )
    assert math.isnan(rank_correlation(np.ones(3), np.arange(3)))


def test_criticality_per_phase_hand_values() -> None:
    from d3p_training.criticality import d3p_by_phase

    chunks = [
        {"phase": "grasp", "predicted_return": 10.0, "nfe": 8},
        {"phase": "grasp", "predicted_return": 20.0, "nfe": 6},
        {"phase": "grasp", "predicted_return": 30.0, "nfe": 4},
        {"phase": "lift", "predicted_return": 50.0, "nfe": 2},
        {"phase": "lift", "predicted_return": 60.0, "nfe": 3},
        {"phase": "place", "predicted_return": 5.0, "nfe": 3},
        {"phase": "place", "predicted_return": 6.0, "nfe": 3},
        {"phase": "place", "predicted_return": 7.0, "nfe": 3},
    ]
    by = d3p_by_phase(chunks)
    assert list(by) == ["grasp", "lift", "place"]  # the order of PHASES; no approach chunk, no approach row
    assert by["grasp"] == {"chunks": 3, "predicted_return_mean": 20.0, "nfe_mean": 6.0, "spearman_criticality_nfe": pytest.approx(1.0)}
    assert by["lift"]["spearman_criticality_nfe"] is None  # two chunks: no correlation reported
    assert by["place"]["spearman_criticality_nfe"] is None  # constant NFE
    assert by["place"]["nfe_mean"] == 3.0 and by["lift"]["predicted_return_mean"] == 55.0


def test_paired_criticality_measures_each_slip_against_its_unperturbed_twin(tmp_path: Path, tiny_checkpoint: Path) -> None:
    from d3p_training.criticality import CriticalityConfig, perturbed_episode, run

    out = tmp_path / "paired"
    cfg = CriticalityConfig(
        expert=tiny_checkpoint, out=out, episodes=10, sampler="fixed:2", workers=1, epochs=2, horizon=16, paired=True,
        noise_std=0.5,
    )  # fmt: skip
    summary = run(cfg)
    rows = {r["seed"]: r for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())}
    twins = {r["seed"]: r for r in map(json.loads, (out / "unperturbed.jsonl").read_text().splitlines())}
    assert set(rows) == set(twins) == set(range(300_000, 300_010))
    for seed, r in rows.items():  # the same step, observation and action: the twin replays the episode up to t
        assert (twins[seed]["t"], twins[seed]["obs"], twins[seed]["action"]) == (r["t"], r["obs"], r["action"])
    # the twin is the episode with the noise drawn and not added, rerun here in-process
    env = TaskEnv("lift")
    policy = load_checkpoint(tiny_checkpoint)
    seed = min(rows, key=lambda s: rows[s]["t"])
    assert perturbed_episode(policy, env, "fixed:2", seed, 0.5, 0.99, 16, perturb=False) == {
        k: v for k, v in twins[seed].items() if k != "wall_s"
    }
    env.close()
    for phase, stats in summary["perturbed_return_by_phase"].items():
        mine = [r for r in rows.values() if r["phase"] == phase]
        assert stats["return_drop_mean"] == pytest.approx(np.mean([twins[r["seed"]]["return"] - r["return"] for r in mine]))
        assert stats["success_unperturbed_rate"] == pytest.approx(np.mean([twins[r["seed"]]["success"] for r in mine]))
    # a rerun collects nothing; a twin file that disagrees with the episodes is refused by name
    before = (out / "unperturbed.jsonl").read_text()
    run(cfg)
    assert (out / "unperturbed.jsonl").read_text() == before
    bad = [json.loads(x) for x in before.splitlines()]
    bad[0]["obs"][0] += 1.0
    (out / "unperturbed.jsonl").write_text("".join(json.dumps(x) + "\n" for x in bad))
    with pytest.raises(RuntimeError, match=f"seed {bad[0]['seed']}: the unperturbed episode diverged"):
        run(cfg)


def test_criticality_study_collects_fits_and_plots_and_resumes(tmp_path: Path, tiny_checkpoint: Path) -> None:
    from d3p_training.criticality import CriticalityConfig, perturbed_episode, run

    out = tmp_path / "crit"
    cfg = CriticalityConfig(
        expert=tiny_checkpoint, out=out, episodes=12, sampler="fixed:2", workers=1, epochs=5, d3p=tiny_checkpoint,
        trace_seeds=[100_000], horizon=24,
    )  # fmt: skip
    summary = run(cfg)
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == list(range(300_000, 300_012))
    for r in rows:
        assert 0 <= r["t"] < 24 and len(r["obs"]) == 19 and len(r["action"]) == 7
        assert 0 <= r["return"] <= sum(0.99**k for k in range(24 - r["t"])) + 1e-9  # reward ≤ 1 a step, from t on
    assert summary["episodes"] == 12 and summary["predictor"]["val_samples"] == 1
    assert (out / "predictor.safetensors").stat().st_size > 1000 and (out / "criticality.png").stat().st_size > 1000
    d3p = summary["d3p"]
    assert d3p["chunks"] == 6 and sum(p["chunks"] for p in d3p["by_phase"].values()) == 6  # 24 steps / Ta = 4
    for phase, mc in summary["perturbed_return_by_phase"].items():
        mine = [r for r in rows if r["phase"] == phase]
        assert mc["episodes"] == len(mine) and mc["success_rate"] == pytest.approx(np.mean([r["success"] for r in mine]))
        assert mc["step_mean"] == pytest.approx(np.mean([r["t"] for r in mine]))
    eps = json.loads((out / "d3p_episodes.json").read_text())
    assert set(d3p["by_phase"]) == {c["phase"] for e in eps for c in e["chunks"]}
    before = [c["nfe"] for e in eps for c in e["chunks"] if e["first_success_step"] is None or c["t"] <= e["first_success_step"]]
    assert d3p["nfe_mean_before_success"] == pytest.approx(np.mean(before))
    assert d3p["nfe_mean_after_success"] is None or len(before) < 6  # None when no chunk started after a success
    # the same seed is the same episode (perturbation step, noise and chains from the seed)
    env = TaskEnv("lift")
    again = perturbed_episode(load_checkpoint(tiny_checkpoint), env, "fixed:2", rows[0]["seed"], 0.1, 0.99, horizon=24)
    env.close()
    assert again["t"] == rows[0]["t"] and again["return"] == rows[0]["return"] and again["action"] == rows[0]["action"]
    # a rerun finds every episode done and collects none
    before = (out / "episodes.jsonl").read_text()
    run(cfg)
    assert (out / "episodes.jsonl").read_text() == before
    # another study reads these episodes instead of running them: the same predictor and D3P half
    other = replace(cfg, out=tmp_path / "again", episodes_from=out)
    again_summary = run(other)
    assert not (other.out / "episodes.jsonl").exists() and (out / "episodes.jsonl").read_text() == before
    assert again_summary["predictor"] == pytest.approx(summary["predictor"], rel=1e-5)  # the same fit, to float noise
    mine, theirs = again_summary["d3p"], summary["d3p"]
    assert mine["chunks"] == theirs["chunks"] and mine["nfe_mean_before_success"] == theirs["nfe_mean_before_success"]
    assert {p: v["nfe_mean"] for p, v in mine["by_phase"].items()} == {p: v["nfe_mean"] for p, v in theirs["by_phase"].items()}
    for bad, why in [
        (replace(other, noise_std=0.2), "other settings \\(noise_std 0.1 there, 0.2 here\\)"),
        (replace(other, episodes=20), "holds seeds 300000-300011, this study asks for 300000-300019"),
        (replace(other, episodes_from=tmp_path), "no summary.json there"),
    ]:
        with pytest.raises(ValueError, match=why):
            run(bad)
    assert cli_main(["criticality", "--expert", str(tiny_checkpoint), "--out", str(tmp_path / "x"), "--episodes-from", str(out)]) == 2
    assert not (tmp_path / "x").exists()  # refused before anything ran (sampler fixed:10 there, fixed:2 here)
