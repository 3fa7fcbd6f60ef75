"""Resume state for long runs, small enough to commit with the checkpoint: safetensors + JSON.

    save_state(out, state)      # out/resume.safetensors (every tensor) + out/resume.json (the rest)
    state = load_state(out)     # the same nested structure back, or None if there is none

``state`` is nested dicts and lists of tensors and JSON values, e.g. a module's and an optimiser's
``state_dict()``. Tensors go to the safetensors file under their path in the structure, so nothing
is pickled and a fresh clone of the repository can resume a run. The two files are written to
temporary names first and carry the same random generation id, so a save interrupted between the
two renames is detected and refused instead of being mixed.

Also ``save_with_state`` / ``load_saved_weights``: an RL run's checkpoint and its resume state saved
so that an interruption anywhere leaves one whole save, and the weights a resume state names loaded
back; ``truncate_log``: drop the rows a run logged after the state it resumes from (RL and BC both
use it), ``upgrade_log_header``: carry a log begun under fewer columns over to today's, and
``SupervisedRun``: the state and log of BC and distillation runs; ``rl_state`` /
``restore_rl_state``: an RL run's state, read back from any earlier version's layout.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import secrets
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from .rl.config import RESUMABLE_FIELDS, RLConfig

TENSORS = "resume.safetensors"
REST = "resume.json"
NEXT_DIR = ".next"  # a checkpoint being saved, until the resume state naming it is written


def _split(value: Any, path: str, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(value, torch.Tensor):
        tensors[path] = value.detach().cpu().contiguous()
        return {"__tensor__": path}
    if isinstance(value, dict):
        if all(isinstance(k, str) for k in value):
            return {k: _split(v, f"{path}/{k}", tensors) for k, v in value.items()}
        if all(isinstance(k, int) for k in value):  # an optimiser's per-parameter state
            return {"__int_keys__": {str(k): _split(v, f"{path}/{k}", tensors) for k, v in value.items()}}
        raise TypeError(f"{path}: dict keys must be all str or all int")
    if isinstance(value, list | tuple):
        return [_split(v, f"{path}/{i}", tensors) for i, v in enumerate(value)]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"{path}: cannot store a {type(value).__name__} in the resume state")


def _join(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(value, dict):
        if "__tensor__" in value:
            return tensors[value["__tensor__"]]
        if "__int_keys__" in value:
            return {int(k): _join(v, tensors) for k, v in value["__int_keys__"].items()}
        return {k: _join(v, tensors) for k, v in value.items()}
    if isinstance(value, list):
        return [_join(v, tensors) for v in value]
    return value


def save_state(directory: Path, state: dict[str, Any]) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    rest = _split(state, "", tensors)
    generation = secrets.token_hex(8)
    tmp_t, tmp_r = directory / (TENSORS + ".tmp"), directory / (REST + ".tmp")
    save_file(tensors, str(tmp_t), metadata={"generation": generation})
    tmp_r.write_text(json.dumps({"generation": generation, "state": rest}, indent=1) + "\n")
    os.replace(tmp_t, directory / TENSORS)
    os.replace(tmp_r, directory / REST)


def load_state(directory: Path) -> dict[str, Any] | None:
    t, r = directory / TENSORS, directory / REST
    if not r.exists() and not t.exists():
        return None
    if not (r.exists() and t.exists()):
        raise ValueError(f"{directory}: one of {TENSORS} and {REST} is missing; the resume state is incomplete")
    doc = json.loads(r.read_text())
    from safetensors import safe_open

    with safe_open(str(t), framework="pt") as f:
        generation = (f.metadata() or {}).get("generation")
    if generation != doc.get("generation"):
        raise ValueError(f"{directory}: {TENSORS} and {REST} come from different saves (interrupted); resume from an earlier copy")
    return _join(doc["state"], load_file(str(t)))


def save_with_state(out: Path, policy: Any, provenance: dict[str, Any], adaptor_trained: bool, state_of: Any) -> None:
    """The checkpoint of ``policy`` and the resume state ``state_of(weights_sha256)`` in ``out``,
    so that an interruption anywhere leaves one whole save: the checkpoint is staged in
    ``out/.next``, the resume state (naming the staged weights) replaces the old one, then the
    staged files move into ``out``. ``load_saved_weights`` finishes a move that was cut short."""
    import shutil

    from d3p_policy import read_manifest, save_checkpoint

    out.mkdir(parents=True, exist_ok=True)
    staged = out / NEXT_DIR
    shutil.rmtree(staged, ignore_errors=True)
    save_checkpoint(policy, staged, provenance=provenance, adaptor_trained=adaptor_trained)
    save_state(out, state_of(read_manifest(staged)["weights"]["sha256"]))
    finish_staged_move(out)


def finish_staged_move(out: Path) -> None:
    import shutil

    from d3p_policy.checkpoint import MANIFEST, WEIGHTS

    staged = out / NEXT_DIR
    for name in (WEIGHTS, MANIFEST):  # the manifest last: it names the weights' sha256
        if (staged / name).exists():
            os.replace(staged / name, out / name)
    shutil.rmtree(staged, ignore_errors=True)


def load_saved_weights(out: Path, policy: Any, sha256: str, state_path: Path) -> None:
    """Load ``policy``'s base network and adaptor from the checkpoint a resume state names: the one
    in ``out``, or a staged one whose move into ``out`` an interruption cut short. Weights other
    than the state's are refused, never mixed."""
    from d3p_policy import load_checkpoint, read_manifest
    from d3p_policy.checkpoint import MANIFEST, WEIGHTS

    staged = out / NEXT_DIR
    if (staged / MANIFEST).exists() and read_manifest(staged)["weights"]["sha256"] == sha256:
        finish_staged_move(out)
    if read_manifest(out)["weights"]["sha256"] != sha256:
        raise ValueError(
            f"{state_path} belongs with weights {sha256[:12]}…, but {out / WEIGHTS} holds others; "
            "the checkpoint and its resume state come from different saves (restore both from one copy)"
        )
    saved = load_checkpoint(out)
    policy.model.load_state_dict(saved.model.state_dict())
    if policy.adaptor is not None:
        if saved.adaptor is None:
            raise ValueError(f"{out} has no adaptor, but this run trains one")
        policy.adaptor.load_state_dict(saved.adaptor.state_dict())


def truncate_log(path: Path, below: int) -> None:
    """Keep the header and the data rows whose first column (an iteration or step number) is below
    ``below``: the rows the resumed state has seen. Rows logged after it are dropped, so every
    iteration appears in the log once."""
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = lines[:1] + [ln for ln in lines[1:] if ln.split(",", 1)[0].isdigit() and int(ln.split(",", 1)[0]) < below]
    path.write_text("".join(kept))


def upgrade_log_header(path: Path, fields: list[str]) -> None:
    """Rewrite a csv log whose header is not ``fields`` (a run begun before a column was added)
    under ``fields``: every kept value stays in its named column, new columns are empty. A log
    with a column ``fields`` lacks is refused rather than cut."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header, rows = reader.fieldnames, list(reader)
    if header is None or list(header) == fields:
        return
    lost = sorted(set(header) - set(fields))
    if lost:
        raise ValueError(f"{path} has columns this version does not log ({', '.join(lost)}); move it aside to resume")
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, restval="", lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


class ResumeMismatchError(ValueError):
    """A resume state written by a different run than the one asked for (other data, other
    options): resuming would mix two runs, so it is refused with what differs."""


def data_fingerprint(*arrays: Any) -> str:
    """SHA-256 of the training samples (their dtype, shape and bytes): the same demonstrations give
    the same fingerprint wherever the file lives and however HDF5 laid it out."""
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


# The options a supervised run may change when it resumes: its length (the cosine schedule is
# recomputed for the new length), how often it saves and logs, and where and how fast it runs. The
# dataset's path may change too (say, demonstrations collected again with the same command): its
# samples' fingerprint is what is checked, as a teacher's weights' digest is, not its path.
SUPERVISED_RESUMABLE = frozenset(
    {"dataset", "teacher", "out", "iterations", "checkpoint_every", "log_every", "threads", "device", "command"}
)


def supervised_identity(config: Any, **data: Any) -> dict[str, Any]:
    """A BC or distillation run's identity: its options but those in ``SUPERVISED_RESUMABLE``, and
    ``data`` (the samples' fingerprint and count, a teacher's digest)."""
    options = {k: v for k, v in asdict(config).items() if k not in SUPERVISED_RESUMABLE}
    return {**options, **data}


class SupervisedRun:
    """The resume state and log of a supervised run (BC, distillation): a model, its EMA, the
    optimiser and the batch generator, plus the iteration and the wall time spent.

        run = SupervisedRun(out, model, ema, opt, gen, identity)  # loads out/resume.* when they exist
        log = run.open_log(["iteration", "loss", ...])   # log.csv, cut back to the resumed iteration
        run.save(step, elapsed)                          # with every checkpoint

    ``identity`` is what a resume must not change (the data's fingerprint, the options that define
    the training problem); a state saved under another identity is refused, naming what differs.
    A state saved before identities were kept resumes unchecked and is given one at its next save.
    """

    def __init__(
        self,
        out: Path,
        model: torch.nn.Module,
        ema: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        generator: torch.Generator,
        identity: dict[str, Any] | None = None,
    ):
        self.out, self.model, self.ema, self.optimizer, self.generator = out, model, ema, optimizer, generator
        self.identity = json.loads(json.dumps(identity or {}, default=str))
        self.step, self.elapsed = 0, 0.0
        out.mkdir(parents=True, exist_ok=True)
        state = load_state(out)
        if state is not None:
            saved = state.get("identity")
            if saved:
                changed = sorted(k for k in set(saved) | set(self.identity) if saved.get(k) != self.identity.get(k))
                if changed:
                    detail = "; ".join(f"{k}: saved {saved.get(k)!r}, now {self.identity.get(k)!r}" for k in changed)
                    raise ResumeMismatchError(
                        f"{out / REST} belongs to another run ({detail}); rerun with the data and options it was "
                        "started with, or train into a new --out"
                    )
            model.load_state_dict(state["model"])
            ema.load_state_dict(state["ema"])
            optimizer.load_state_dict(state["optimizer"])
            generator.set_state(state["generator"])
            self.step, self.elapsed = int(state["step"]), float(state["elapsed"])
            print(f"resuming from iteration {self.step} ({out / REST})", flush=True)

    def open_log(self, header: list[str]) -> tuple[Any, Any]:
        """(file, csv writer) of ``log.csv``: new with ``header`` on a fresh run, else appended to
        after dropping the rows logged past the resumed state (rows are logged at completed steps)."""
        path = self.out / "log.csv"
        new = not path.exists() or self.step == 0
        if not new:
            truncate_log(path, self.step + 1)
        f = open(path, "w" if new else "a", newline="")
        writer = csv.writer(f, lineterminator="\n")
        if new:
            writer.writerow(header)
        return f, writer

    def save(self, step: int, elapsed: float) -> None:
        save_state(
            self.out,
            {
                "model": self.model.state_dict(),
                "ema": self.ema.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(),
                "step": step,
                "elapsed": elapsed,
                "identity": self.identity,
            },
        )


# --- an RL run's state ------------------------------------------------------------------------------
# What an RL run (rl/trainer.py) resumes from, besides its checkpoint's weights: its counters and
# these parts, each with state_dict()/load_state_dict() (None where the run has none: a DPPO run
# has no adaptor critic or adaptor optimiser).
RL_PARTS = ("critic", "adaptor_critic", "actor_opt", "critic_opt", "adaptor_opt", "scaler")


@dataclass
class RLProgress:
    """Where an RL run stands: iteration, wall time and environment steps so far, its stage
    tracker's fields, and one entry per sitting (process) that trained it."""

    iteration: int = 0
    wall_s: float = 0.0
    env_steps: int = 0
    stage: dict[str, Any] = field(default_factory=dict)
    sittings: list[dict[str, Any]] = field(default_factory=list)


def rl_state(config: RLConfig, progress: RLProgress, parts: dict[str, Any], weights_sha256: str) -> dict[str, Any]:
    """The resume state of an RL run. The base network and the adaptor are the checkpoint's
    weights (model.safetensors), not stored twice: ``weights_sha256`` names the weights the rest
    of the state belongs with."""
    state = {"config": config.to_dict(), **asdict(progress), "weights_sha256": weights_sha256}
    state.update({name: None if parts[name] is None else parts[name].state_dict() for name in RL_PARTS})
    return state


def restore_rl_state(out: Path, config: RLConfig, policy: Any, parts: dict[str, Any]) -> RLProgress | None:
    """Load ``out``'s resume state into ``policy`` and ``parts`` and return the run's progress, or
    None on a fresh ``out``. A state written with another configuration (but for the fields a
    resumed run may change, ``RESUMABLE_FIELDS``) is refused, and so is an ``out`` that holds a
    checkpoint without a resume state, which a fresh start would overwrite. States of earlier versions are read too: without ``env_steps`` (0),
    with the weights inside the state (before they were left to the checkpoint), and without
    ``sittings`` (rebuilt from the checkpoint's manifest)."""
    s = load_state(out)
    if s is None:
        if (out / "manifest.json").exists():  # a save writes the resume state before the manifest
            raise ResumeMismatchError(
                f"{out} holds a checkpoint but no resume state (a finished run whose resume state left the tree, "
                "or another stage's checkpoint); training would overwrite it. Use a new --out"
            )
        return None
    path = out / REST
    saved, mine = RLConfig.from_dict(s["config"]).to_dict(), config.to_dict()  # fields added since: their defaults
    changed = sorted(k for k in mine if k not in RESUMABLE_FIELDS and mine[k] != saved[k])
    if changed:
        raise ResumeMismatchError(f"{path} was written with a different config ({', '.join(changed)}); use a new --out or the same options")
    if "model" in s:  # states saved before the weights were left to the checkpoint
        policy.model.load_state_dict(s["model"])
        if policy.adaptor is not None:
            policy.adaptor.load_state_dict(s["adaptor"])
    else:
        load_saved_weights(out, policy, s["weights_sha256"], path)
    for name in RL_PARTS:
        if parts[name] is not None:
            parts[name].load_state_dict(s[name])
    progress = RLProgress(int(s["iteration"]), float(s["wall_s"]), int(s.get("env_steps", 0)), dict(s["stage"]))
    progress.sittings = list(s.get("sittings") or _sittings_before_they_were_kept(out, progress.iteration))
    return progress


def _sittings_before_they_were_kept(out: Path, iteration: int) -> list[dict[str, Any]]:
    """A state saved before sittings were recorded: what its checkpoint's manifest says of the
    last sitting (its revision); where that sitting and the ones before it started is unknown."""
    from d3p_policy import read_manifest

    try:
        revision = read_manifest(out)["provenance"].get("git_revision")
    except (OSError, ValueError, KeyError):
        return []
    return [{"from_iteration": None, "until_iteration": iteration, "git_revision": revision, "started": None}]
