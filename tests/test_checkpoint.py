"""Checkpoint round trip and each refusal case."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import KEYS, make_policy

from d3p_policy import (
    CheckpointIncompatibleError,
    CheckpointMissingError,
    CheckpointTamperedError,
    CheckpointTruncatedError,
    DiffusionPolicy,
    Normalizer,
    golden,
    load_checkpoint,
    save_checkpoint,
)


@pytest.fixture()
def saved(tmp_path: Path) -> tuple[DiffusionPolicy, Path]:
    policy = make_policy(hidden_dim=32)
    d = save_checkpoint(policy, tmp_path / "ckpt", provenance={"command": "test"})
    return policy, d


def test_round_trip_gives_identical_outputs(saved: tuple[DiffusionPolicy, Path]) -> None:
    policy, d = saved
    loaded = load_checkpoint(d)
    obs = np.random.default_rng(1).normal(size=(3, 19)).astype(np.float32)
    for sampler in ("fixed:10", "fixed:3", "d3p"):
        a, ca = policy.eval().sample(obs, sampler, generator=torch.Generator().manual_seed(5))
        b, cb = loaded.sample(obs, sampler, generator=torch.Generator().manual_seed(5))
        np.testing.assert_array_equal(a, b)
        assert ca.nfe.tolist() == cb.nfe.tolist()
    manifest = json.loads((d / "manifest.json").read_text())
    assert manifest["spec"]["obs_keys"] == list(KEYS)
    assert manifest["adaptor"]["trained"] is False
    assert manifest["provenance"]["command"] == "test"


def test_missing(tmp_path: Path, saved: tuple[DiffusionPolicy, Path]) -> None:
    with pytest.raises(CheckpointMissingError, match="does not exist"):
        load_checkpoint(tmp_path / "nope")
    _, d = saved
    (d / "model.safetensors").unlink()
    with pytest.raises(CheckpointMissingError, match="no weights file"):
        load_checkpoint(d)


def test_truncated(saved: tuple[DiffusionPolicy, Path]) -> None:
    _, d = saved
    w = d / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-100])
    with pytest.raises(CheckpointTruncatedError, match="truncated"):
        load_checkpoint(d)


def test_tampered(saved: tuple[DiffusionPolicy, Path]) -> None:
    _, d = saved
    w = d / "model.safetensors"
    blob = bytearray(w.read_bytes())
    blob[-5] ^= 0xFF
    w.write_bytes(bytes(blob))
    with pytest.raises(CheckpointTamperedError, match="SHA-256"):
        load_checkpoint(d)


def test_incompatible_schema(saved: tuple[DiffusionPolicy, Path]) -> None:
    _, d = saved
    m = json.loads((d / "manifest.json").read_text())
    m["schema_version"] = 99
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CheckpointIncompatibleError, match="schema_version 99"):
        load_checkpoint(d)


def test_incompatible_shapes(saved: tuple[DiffusionPolicy, Path]) -> None:
    _, d = saved
    m = json.loads((d / "manifest.json").read_text())
    m["network"]["hidden_dim"] = 64  # weights were saved at width 32
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CheckpointIncompatibleError, match="wrong shape"):
        load_checkpoint(d)


def test_truncated_manifest(saved: tuple[DiffusionPolicy, Path]) -> None:
    _, d = saved
    text = (d / "manifest.json").read_text()
    (d / "manifest.json").write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointTruncatedError, match="not valid JSON"):
        load_checkpoint(d)


def test_d3p_sampler_needs_adaptor(tmp_path: Path) -> None:
    policy = make_policy(adaptor=False, hidden_dim=32)
    d = save_checkpoint(policy, tmp_path / "noadaptor")
    loaded = load_checkpoint(d)
    with pytest.raises(ValueError, match="needs a checkpoint with an adaptor"):
        loaded.sample(np.zeros((1, 19), np.float32), "d3p")
    with pytest.raises(ValueError, match="obs must have shape"):
        loaded.sample(np.zeros((1, 18), np.float32), "fixed:2")


def test_quaternion_observations_get_one_sign_and_survive_the_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(200, 19)).astype(np.float32)
    q = np.array([1.0, 0.02, 0.0, 0.01], np.float32)
    q /= np.linalg.norm(q)
    flips = np.where(rng.random(200) < 0.5, -1.0, 1.0).astype(np.float32)[:, None]
    obs[:, 3:7] = q * flips  # the same rotation, signed at random (as robosuite does near w = 0)
    norm = Normalizer.fit(obs, rng.normal(size=(200, 7)).astype(np.float32), [(3, 7)])
    canon = norm.canonicalize_obs(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(canon[:, 3:7], np.tile(q, (200, 1)), atol=1e-6)
    np.testing.assert_array_equal(canon[:, :3], obs[:, :3])  # other dims untouched
    restored = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    x = torch.as_tensor(obs[:5])
    torch.testing.assert_close(restored.normalize_obs(x), norm.normalize_obs(x))
    # A manifest written before quaternion slices existed still loads, with no canonicalisation.
    legacy = {k: v for k, v in norm.to_dict().items() if not k.startswith("obs_quat")}
    assert Normalizer.from_dict(legacy).quat_slices == []


# What the repository keeps (docs/design.md): a finished run keeps its weights, manifest and logs;
# its resume state and stage snapshots leave the tree. A run in progress that commits its resume
# state names itself in checkpoints/in-progress.txt until it finishes (and is pinned only then).
IN_PROGRESS = golden.in_progress(Path(__file__).resolve().parent.parent / "checkpoints")
SNAPSHOTS_RESULTS_USE = {"can-d3p/stage1", "square-d3p/stage1"}  # the fixed-K DPPO rows were evaluated on them
# 181 MiB on 2026-12-24, before issue 35's Square runs on human-style data (each Square checkpoint is
# 8.5 MiB: BC, two D3P and two DPPO runs add ~45); the whole tree then stays well under the
# 512 MiB a submission may hold. Past this limit, prune superseded runs rather than raise it.
TREE_LIMIT_MIB = 240
# What a run in progress commits on top, until it finishes: its resume state (19.7 MB for a Square
# D3P run) and stage-1 snapshot (8.5 MiB).
WITH_RUNS_IN_PROGRESS_LIMIT_MIB = 300


def _transient(path: Path, root: Path) -> bool:
    """A file that leaves the tree when its run finishes: an in-progress run's resume state or snapshot."""
    run, *rest = path.relative_to(root).parts
    return run in IN_PROGRESS and (path.name.startswith("resume.") or (len(rest) > 1 and rest[0].startswith("stage")))


def test_the_repository_keeps_no_resume_state_of_finished_runs() -> None:
    root = Path(__file__).resolve().parent.parent / "checkpoints"
    holding = {p.parent.name for p in root.glob("*/resume.*")}
    assert holding <= IN_PROGRESS, sorted(holding - IN_PROGRESS)
    assert IN_PROGRESS <= holding, (
        f"in-progress.txt names runs with no resume state (finished? remove them): {sorted(IN_PROGRESS - holding)}"
    )
    snapshots = {str(p.parent.relative_to(root)) for p in root.glob("*/stage*/manifest.json")}
    assert snapshots <= SNAPSHOTS_RESULTS_USE | {f"{r}/stage1" for r in IN_PROGRESS}, sorted(snapshots - SNAPSHOTS_RESULTS_USE)
    files = [p for p in root.rglob("*") if p.is_file()]
    kept = sum(p.stat().st_size for p in files if not _transient(p, root)) / 2**20
    assert kept < TREE_LIMIT_MIB, f"checkpoints/ keeps {kept:.0f} MiB (limit {TREE_LIMIT_MIB} MiB)"
    size = sum(p.stat().st_size for p in files) / 2**20
    assert size < WITH_RUNS_IN_PROGRESS_LIMIT_MIB, (
        f"checkpoints/ holds {size:.0f} MiB with the runs in progress (limit {WITH_RUNS_IN_PROGRESS_LIMIT_MIB})"
    )
    for manifest in root.glob("*/manifest.json"):  # what a result needs stays: the weights the manifest names
        weights = json.loads(manifest.read_text())["weights"]
        assert (manifest.parent / weights["file"]).stat().st_size == weights["bytes"], manifest.parent.name


def test_a_run_in_progress_is_left_out_of_the_finished_checkpoints(tmp_path: Path) -> None:
    for name in ("done", "running", "other"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_text("{}")
    (tmp_path / "in-progress.txt").write_text("# resumed next session\nrunning  # stage 2\n\n")
    assert golden.in_progress(tmp_path) == {"running"}
    assert [p.name for p in golden.checkpoints(tmp_path)] == ["done", "other"]
    (tmp_path / "in-progress.txt").unlink()
    assert [p.name for p in golden.checkpoints(tmp_path)] == ["done", "other", "running"]
