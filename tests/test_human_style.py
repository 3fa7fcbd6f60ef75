"""Human-style demonstrations (``collect --style human``): per-episode strategies the observation
does not reveal, and teleoperation variety, on the real robosuite tasks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import quat_matrix

from d3p_sim import TaskEnv
from d3p_training.collect import rollout_expert
from d3p_training.experts import ExpertConfig, Human, SquareExpert, _wrap, _yaw_of, make_expert

HUMAN = ExpertConfig(action_noise=0.1, jitter=0.01, style="human")


def _draws(task: str, seeds: range, config: ExpertConfig = HUMAN) -> list[dict[str, str]]:
    """The strategies a task's expert draws on each seed (reset only, no episode run)."""
    env = TaskEnv(task)
    out = []
    for seed in seeds:
        env.reset(seed=seed)
        expert = make_expert(task, config, seed=seed)
        expert.reset(env)
        out.append(dict(expert.strategy))
    env.close()
    return out


@pytest.mark.parametrize(
    "task, name, choices",
    [("lift", "faces", {"nearer", "quarter turn"}), ("can", "route", {"near arc", "high arc"}), ("square", "place", {"nearest", "next"})],
)
def test_each_episode_draws_its_strategy(task: str, name: str, choices: set[str]) -> None:
    """Over 16 seeds a human expert takes each of its strategies, about evenly; the scripted one always
    takes its single strategy and draws nothing for it."""
    drawn = [d[name] for d in _draws(task, range(16))]
    assert set(drawn) == choices, drawn
    assert min(drawn.count(c) for c in choices) >= 3, drawn
    scripted = _draws(task, range(4), ExpertConfig(action_noise=0.1, jitter=0.01))
    assert all(len(set(d.values()) - {"rule", "nearer", "nearest", "straight"}) == 0 for d in scripted), scripted


def test_scripted_episodes_are_unchanged_by_the_human_machinery() -> None:
    """The scripted expert draws no random number for the human style: two runs of one seed record
    the same labels, and none of them is a pause (all-zero motion with the gripper held)."""
    env = TaskEnv("lift")
    a = rollout_expert(env, 7, ExpertConfig(action_noise=0.1, jitter=0.01), post_success_steps=0)[0]
    b = rollout_expert(env, 7, ExpertConfig(action_noise=0.1, jitter=0.01), post_success_steps=0)[0]
    env.close()
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.any(np.all(a.actions[:, :6] == 0.0, axis=1))


def test_lift_quarter_turn_grasps_across_the_other_faces() -> None:
    """Two human Lift episodes that drew different face pairs both lift the cube, and at the grasp their
    wrists differ from the cube's yaw by a quarter turn (mod pi)."""
    env = TaskEnv("lift")
    seen: dict[str, float] = {}
    for seed in range(40):
        env.reset(seed=seed)
        probe = make_expert("lift", HUMAN, seed=seed)
        probe.reset(env)
        if probe.strategy["faces"] in seen:
            continue
        ep, ok, _, drew = rollout_expert(env, seed, HUMAN, post_success_steps=0)
        assert ok and drew == probe.strategy, (seed, drew)
        closing = int(np.flatnonzero(ep.actions[:, 6] > 0)[0])  # the first closing label
        wrist = _yaw_of(quat_matrix(ep.obs["robot0_eef_quat"][closing]))
        cube = _yaw_of(quat_matrix(ep.obs["object"][closing, 3:7]))
        seen[drew["faces"]] = _wrap(wrist - cube)
        if len(seen) == 2:
            break
    env.close()
    assert set(seen) == {"nearer", "quarter turn"}, seen
    offset = abs(math.remainder(seen["quarter turn"] - seen["nearer"], math.pi))
    assert offset == pytest.approx(math.pi / 2, abs=0.25), seen


def test_human_episodes_pause_and_close_late() -> None:
    """Teleoperation variety shows in the labels: across a few human Lift episodes some record a pause
    (steps of zero motion, gripper held) and some keep the gripper open at the grasp pose before closing."""
    env = TaskEnv("lift")
    paused = late = 0
    for seed in range(6):
        env.reset(seed=seed)
        probe = make_expert("lift", HUMAN, seed=seed)
        probe.reset(env)
        ep, ok, _, _ = rollout_expert(env, seed, HUMAN, post_success_steps=0)
        assert ok, seed
        still = np.all(ep.actions[:, :6] == 0.0, axis=1)
        runs = np.diff(np.flatnonzero(np.diff(np.r_[0, still.astype(int), 0])))[::2] if still.any() else []
        paused += any(Human.pause_steps[0] <= r for r in runs)
        late += probe.close_delay > 0
    env.close()
    assert paused >= 2 and late >= 2, (paused, late)


def test_square_other_grasp_turns_the_wrist_past_pi_and_inserts() -> None:
    """A human Square episode that drew the other grasp (where it fits) turns the wrist beyond pi, which
    the scripted expert never does, and still puts the nut on the peg."""
    env = TaskEnv("square")
    for seed in range(5000, 5060):
        env.reset(seed=seed)
        expert = make_expert("square", HUMAN, seed=seed)
        expert.reset(env)
        assert isinstance(expert, SquareExpert)
        if expert.strategy["grasp"] != "other" or expert._grasp_yaw(expert._nut(env)[1], expert.yaw) <= math.pi:
            continue
        turned, ok = expert.yaw, False
        for _ in range(env.spec.horizon):
            _, noisy = expert.act(env)
            ok = env.step(noisy)[2]
            turned = max(turned, expert.yaw)  # the wrist's yaw, unwrapped since the reset
            if ok:
                break
        if ok:  # the expert fails about 1 in 20; otherwise take the next such seed
            assert turned > math.pi + 0.1, (seed, turned)
            assert (
                abs(_wrap(_yaw_of(expert.eef(env)[1]) - expert.yaw)) < 0.2
            )  # the unwrapped yaw is the measured one (one step ago), mod 2 pi
            break
    else:
        pytest.fail("no seed in 5000-5059 drew a fitting other grasp past pi and succeeded")
    env.close()


def test_human_style_is_refused_where_it_means_nothing() -> None:
    with pytest.raises(ValueError, match="style"):
        ExpertConfig(style="teleop")
    with pytest.raises(ValueError, match="gate"):
        make_expert("gate", ExpertConfig(style="human"))


def test_square_other_grasp_is_fixed_for_the_episode() -> None:
    """The other grasp grips the handle, fits the human wrist range, and does not depend on where the
    wrist has turned to (taken from the wrist's yaw now, the "current" rule's choice would flip
    halfway through the turn, and the wrist would hover between the two grasps)."""
    for rule in ("current", "home"):
        expert = SquareExpert(ExpertConfig(style="human", grasp_yaw=rule))
        expert.far_grasp, expert.start_yaw = True, 1.55
        lo, top = SquareExpert.yaw_range[0], SquareExpert.human_yaw_top
        for nut_yaw in np.linspace(-math.pi, math.pi, 361):
            grasps = {round(expert._grasp_yaw(float(nut_yaw), wrist), 9) for wrist in np.linspace(lo, top, 23)}
            assert len(grasps) == 1, (rule, nut_yaw, grasps)
            g = grasps.pop()
            assert lo <= g <= top and abs(math.remainder(g - nut_yaw - math.pi / 2, math.pi)) < 1e-6, (rule, nut_yaw, g)


def test_idle_executed_keeps_pauses_and_late_closes_out_of_the_labels() -> None:
    """``idle="executed"`` runs the very same episode as "recorded" (the executed actions, hence the
    observations, are identical), but where "recorded" labels a pause (no motion) or a late close
    (gripper open at the grasp), its labels keep the expert's command."""
    env = TaskEnv("lift")
    differing = 0
    for seed in range(4):
        rec = rollout_expert(env, seed, HUMAN, post_success_steps=0)[0]
        exe = rollout_expert(env, seed, ExpertConfig(action_noise=0.1, jitter=0.01, style="human", idle="executed"), post_success_steps=0)[
            0
        ]
        for k in rec.obs:
            np.testing.assert_array_equal(rec.obs[k], exe.obs[k])
        paused = np.all(rec.actions[:, :6] == 0.0, axis=1)
        assert not np.any(np.all(exe.actions[:, :6] == 0.0, axis=1)), seed
        changed = np.any(rec.actions != exe.actions, axis=1)
        late = (rec.actions[:, 6] < 0) & (exe.actions[:, 6] > 0)
        assert np.array_equal(changed, paused | late), seed  # only there
        differing += int(changed.sum())
    env.close()
    assert differing > 10, differing
    with pytest.raises(ValueError, match="idle"):
        ExpertConfig(idle="sometimes")
