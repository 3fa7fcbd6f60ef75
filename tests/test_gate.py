"""The controlled task (``d3p_sim.gate``): its physics, its demonstrations, and that the part
where they are bimodal is the part the module says it is."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from d3p_sim import TASKS, Chunk, gate, make_env, run_episode
from d3p_training.collect import rollout_expert
from d3p_training.experts import ExpertConfig


def _at(env, x: float, y: float) -> None:
    env.reset(seed=0)
    env.pos = np.array([x, y])


def test_the_wall_crashes_the_mass_outside_the_gates_and_lets_it_through_them() -> None:
    env = make_env("gate")
    _at(env, -gate.WALL_HALF - 0.01, 0.0)
    obs, reward, success = env.step(np.array([1.0, 0.0]))
    assert obs[0] == pytest.approx(-gate.WALL_HALF - 0.01) and tuple(obs[2:]) == (0.0, 0.0) and not success and env.crashed
    obs, *_ = env.step(np.array([-1.0, 1.0]))
    assert obs[0] == pytest.approx(-gate.WALL_HALF - 0.01) and obs[1] == 0.0  # a crash is for the rest of the episode
    _at(env, -gate.WALL_HALF - 0.01, gate.GATE_Y)
    for _ in range(3):
        obs, *_ = env.step(np.array([1.0, 0.0]))
    assert obs[0] > gate.WALL_X + gate.WALL_HALF and not env.crashed  # through the gate
    assert tuple(obs[2:]) == pytest.approx((1.0, 0.0))  # the velocity: the last step's displacement / SPEED
    _at(env, gate.GOAL_X - 0.01, 0.0)
    assert env.step(np.array([1.0, 0.0]))[1:] == (1.0, True)


def test_episodes_are_a_function_of_their_seed() -> None:
    env = make_env("gate")
    assert np.array_equal(env.reset(seed=7), env.reset(seed=7)) and not np.array_equal(env.reset(seed=7), env.reset(seed=8))
    assert {k: v.shape for k, v in env.observation().items()} == {"agent_pos": (2,), "agent_vel": (2,)}
    spec = TASKS["gate"]
    assert spec.obs_keys == ("agent_pos", "agent_vel") and spec.obs_dim == 4 and spec.action_dim == 2


def test_the_demonstrations_succeed_take_both_gates_and_disagree_only_at_the_decision_line() -> None:
    env = make_env("gate")
    vertical: dict[str, list[float]] = {}
    deciding: list[float] = []  # within a chunk (4 steps) before the decision line, not turned yet
    gates: Counter = Counter()
    failed = []
    for seed in range(60):
        ep, ok, _, _ = rollout_expert(env, seed, ExpertConfig(action_noise=0.1, jitter=0.01), post_success_steps=5)
        if not ok:  # the executed noise can push the mass into a gate's edge (about 5% of episodes)
            failed.append(seed)
            continue
        gates[np.sign(ep.obs["agent_pos"][-1][1])] += 1
        flat = np.concatenate([ep.obs["agent_pos"], ep.obs["agent_vel"]], axis=1)
        for i, obs in enumerate(flat):
            before_jitter = obs[0] < gate.DECIDE_X - 0.01  # the expert's decision line is jittered by up to 0.01
            vertical.setdefault("before" if before_jitter else gate.phase(obs), []).append(float(ep.actions[i, 1]))
            if -4 * gate.SPEED <= obs[0] - gate.DECIDE_X < 0:
                deciding.append(float(ep.actions[i : i + 4, 1].sum()))  # the chunk asked for here
    assert len(failed) <= 6, failed
    assert rollout_expert(env, 32, ExpertConfig(), post_success_steps=0)[1]  # without noise it does not fail
    assert min(gates.values()) >= 15, gates  # both gates, about evenly
    # The recorded (clean) vertical action: both signs in the chunks that hold the turn, none before.
    deciding_a = np.array(deciding)
    assert (deciding_a > 0.5).mean() > 0.2 and (deciding_a < -0.5).mean() > 0.2
    assert np.all(np.abs(vertical["before"]) < 1e-9) and np.all(np.abs(vertical["goal"]) < 0.3)  # the last height corrections
    assert {"turn", "exit", "goal"} <= set(vertical)


def test_going_straight_on_crashes() -> None:
    """The average of the two turns (straight on) fails: what a mode-averaging sampler does."""
    ep = run_episode(make_env("gate"), lambda obs: Chunk(np.tile([1.0, 0.0], (4, 1))), seed=3)
    assert not ep.success and ep.total_return == 0.0


def test_trace_labels_gate_chunks_with_gate_phases() -> None:
    """``d3p-train trace`` (and the criticality study, through the same tracker) read gate's phases."""
    from pathlib import Path

    from d3p_training.trace import trace_episode

    root = Path(__file__).resolve().parent.parent
    tr = trace_episode(root / "checkpoints" / "gate-bc", "fixed:2", seed=100_000)
    phases = [c["phase"] for c in tr["chunks"]]
    assert set(phases) <= set(gate.PHASES) and phases[:2] == ["start", "approach"] and "turn" in phases
    assert tr["nfe_by_phase"] == {p: 2.0 for p in dict.fromkeys(phases)}
