"""Issue 35's controlled check: on ``gate``, where the steps that matter are known (the start and
the turn, ``d3p_sim.gate.CRITICAL``), the adaptor learns to spend its steps there.

The adaptor is trained on the committed BC policy held fixed (``--no-train-base``): with the base
fine-tuned too, DPPO makes one-step chains succeed on this task (docs/results-notes.md) and
there is nothing left to allocate, so only a held base tests what the adaptor learns. The recipe
is the one docs/training.md gives ("Training an adaptor that allocates"). It passes on two
training seeds, and fails with the adaptor's learning rate at zero (the adaptor then stays at its
initial, state-independent stride: critical over rest 1.0). The evaluation seeds (700000+) are
apart from those the recipe was settled on (100000+) and those the results quote (400000+).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from d3p_training.rl.config import preset
from d3p_training.rl.trainer import Trainer
from d3p_training.trace import phase_allocation

ROOT = Path(__file__).resolve().parent.parent
GATE_BC = ROOT / "checkpoints" / "gate-bc"
EVAL_SEED = 700_000
EPISODES = 100


def allocation_recipe(seed: int) -> dict:
    """docs/training.md's recipe ("An adaptor that allocates"), as RLConfig fields."""
    return {
        "seed": seed,
        "iterations": 600,
        "train_base": False,
        "adaptor_credit": "chain",
        "adaptor_env_lambda": 0.0,
        "adaptor_init_stride": 10.0,
        "adaptor_init_log_std": 0.7,
        "adaptor_lr": 1e-3,
        "adaptor_clip": 0.1,
        "beta": 1.0,
        "zeta2": 1.0,
        "eval_every": None,
    }


@pytest.fixture(scope="module")
def fixed10() -> float:
    """The success of ten fixed steps (the BC policy's, the base held here) on the same seeds."""
    return phase_allocation(GATE_BC, "fixed:10", EPISODES, EVAL_SEED)["success_rate"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_the_adaptor_spends_its_steps_where_they_matter(tmp_path: Path, seed: int, fixed10: float) -> None:
    out = tmp_path / f"gate-d3p-held-s{seed}"
    Trainer(preset("gate", **allocation_recipe(seed)), GATE_BC, out).run()
    r = phase_allocation(out, "d3p", EPISODES, EVAL_SEED)
    assert r["critical_over_rest"] >= 2.0, r
    assert r["success_rate"] >= fixed10 - 0.02, (r, fixed10)
    assert r["nfe_mean"] < 2.0, r  # and it is cheap: fewer steps on average than two fixed ones
