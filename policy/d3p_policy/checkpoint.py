"""Checkpoint format: a directory with ``model.safetensors`` (weights) and ``manifest.json``.

The manifest says what the weights are (schema version, task, observation keys and shapes, action
shape, schedule, network and adaptor configs, normalisation statistics) and where they came from
(command, git revision, wall time, evaluation summary). It records the SHA-256 of the weights file,
so a loader can tell a truncated file from a tampered one. Nothing here unpickles.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from .networks import AdaptorConfig, NetworkConfig
from .policy import DiffusionPolicy, Normalizer, PolicySpec
from .schedule import NoiseSchedule

SCHEMA_VERSION = 1
FORMAT = "d3p-checkpoint"
WEIGHTS = "model.safetensors"
MANIFEST = "manifest.json"
REQUIRED_FIELDS = ("task", "spec", "schedule", "network", "normalization", "weights")


class CheckpointError(Exception):
    """Base of every refusal to load a checkpoint."""


class CheckpointMissingError(CheckpointError):
    """The directory, its manifest or its weights file does not exist."""


class CheckpointTruncatedError(CheckpointError):
    """The weights file is shorter than the manifest says, or cannot be parsed."""


class CheckpointTamperedError(CheckpointError):
    """The weights file has the right size but not the checksum the manifest records."""


class CheckpointIncompatibleError(CheckpointError):
    """The checkpoint is intact but of another schema, or its tensors do not fit its configs."""


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    """Write via a temporary file and rename, so a crash never leaves a half-written file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
    try:
        os.chmod(tmp, 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(
    policy: DiffusionPolicy,
    directory: str | os.PathLike,
    provenance: dict[str, Any] | None = None,
    evaluation: dict[str, Any] | None = None,
    adaptor_trained: bool = False,
    extra_tensors: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write ``policy`` to ``directory`` (created if needed). Returns the directory.

    ``extra_tensors`` (e.g. a critic) are stored under their own names; loading ignores them
    unless asked (``load_tensors``).
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in policy.model.state_dict().items()}
    if policy.adaptor is not None:
        tensors.update({f"adaptor.{k}": v.detach().cpu().contiguous() for k, v in policy.adaptor.state_dict().items()})
    for k, v in (extra_tensors or {}).items():
        tensors[f"extra.{k}"] = v.detach().cpu().contiguous()
    blob = st_save(tensors)
    manifest = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "task": policy.spec.task,
        "spec": policy.spec.to_dict(),
        "schedule": policy.schedule.to_dict(),
        "network": policy.model.config.to_dict(),
        "adaptor": None if policy.adaptor is None else {"config": policy.adaptor.config.to_dict(), "trained": bool(adaptor_trained)},
        "normalization": policy.normalizer.to_dict(),
        "weights": {"file": WEIGHTS, "bytes": len(blob), "sha256": _sha256(blob)},
        "provenance": provenance or {},
        "evaluation": evaluation or {},
    }
    _atomic_write(d / WEIGHTS, blob)
    _atomic_write(d / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode())
    return d


def read_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """Parse and check a manifest's format and schema version."""
    d = Path(directory)
    path = d / MANIFEST
    if not d.is_dir():
        raise CheckpointMissingError(f"checkpoint directory {d} does not exist")
    if not path.is_file():
        raise CheckpointMissingError(f"checkpoint {d} has no {MANIFEST}")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointTruncatedError(f"{path} is not valid JSON (truncated or corrupt): {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CheckpointIncompatibleError(f"{path} is not a {FORMAT} manifest")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise CheckpointIncompatibleError(f"{path} has schema_version {version!r}; this build reads schema_version {SCHEMA_VERSION}")
    missing = [k for k in REQUIRED_FIELDS if k not in manifest]
    if missing:
        raise CheckpointIncompatibleError(f"{path}: manifest field missing: {', '.join(missing)}")
    w = manifest["weights"]
    if not (
        isinstance(w, dict)
        and isinstance(w.get("file"), str)
        and isinstance(w.get("bytes"), int)
        and not isinstance(w.get("bytes"), bool)
        and isinstance(w.get("sha256"), str)
    ):
        raise CheckpointIncompatibleError(
            f"{path}: manifest field 'weights' must be {{file: str, bytes: int, sha256: str}}, got {w!r}"[:500]
        )
    return manifest


def weights_path(directory: str | os.PathLike, manifest: dict[str, Any]) -> Path:
    """The weights file the manifest names, refused unless it lies inside the checkpoint directory
    (after resolving ``..`` and symlinks: a manifest must not make a loader read another file)."""
    d = Path(directory)
    name = manifest["weights"]["file"]
    root = d.resolve()
    target = (d / name).resolve()
    if Path(name).is_absolute() or not target.is_relative_to(root) or target == root:
        raise CheckpointIncompatibleError(f"{d / MANIFEST}: weights file {name!r} is outside the checkpoint directory; refused")
    return target


def load_tensors(directory: str | os.PathLike, manifest: dict[str, Any] | None = None) -> dict[str, torch.Tensor]:
    """The verified tensors of a checkpoint (size and SHA-256 checked against the manifest)."""
    d = Path(directory)
    manifest = manifest or read_manifest(d)
    info = manifest["weights"]
    path = weights_path(d, manifest)
    if not path.is_file():
        raise CheckpointMissingError(f"checkpoint {d} has no weights file {info['file']}")
    blob = path.read_bytes()
    if len(blob) < info["bytes"]:
        raise CheckpointTruncatedError(f"{path} has {len(blob)} bytes, the manifest says {info['bytes']}: truncated")
    if len(blob) != info["bytes"] or _sha256(blob) != info["sha256"]:
        raise CheckpointTamperedError(f"{path} does not match the SHA-256 recorded in its manifest: modified")
    try:
        return st_load(blob)
    except (SafetensorError, ValueError) as e:  # checksum matched, so the writer produced this
        raise CheckpointIncompatibleError(f"{path} is not a safetensors file: {e}") from None


def _strict_load(module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str, where: Path) -> None:
    state = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        raise CheckpointIncompatibleError(
            f"{where}: tensors do not fit the manifest's config ({prefix[:-1]}): "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}, wrong shape {wrong[:5]}"
        )
    module.load_state_dict(state)


def load_checkpoint(directory: str | os.PathLike, device: str | torch.device = "cpu") -> DiffusionPolicy:
    """Load a checkpoint into a ``DiffusionPolicy`` in eval mode on ``device``."""
    d = Path(directory)
    manifest = read_manifest(d)
    tensors = load_tensors(d, manifest)
    try:
        s = manifest["spec"]
        spec = PolicySpec(
            task=s["task"],
            obs_keys=tuple(s["obs_keys"]),
            obs_shapes={k: list(v) for k, v in s["obs_shapes"].items()},
            action_dim=int(s["action_dim"]),
            horizon_steps=int(s["horizon_steps"]),
            act_steps=int(s["act_steps"]),
        )
        network = NetworkConfig(**manifest["network"])
        schedule = NoiseSchedule(**manifest["schedule"])
        adaptor = None
        if manifest.get("adaptor"):
            a = dict(manifest["adaptor"]["config"])
            a["hidden_dims"] = tuple(a["hidden_dims"])
            adaptor = AdaptorConfig(**a)
        normalizer = Normalizer.from_dict(manifest["normalization"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointIncompatibleError(f"{d / MANIFEST}: manifest field missing or invalid: {e!r}") from None
    if network.obs_dim != spec.obs_dim or normalizer.obs_min.numel() != spec.obs_dim:
        raise CheckpointIncompatibleError(f"{d}: observation size differs between spec, network and normaliser")
    policy = DiffusionPolicy(spec, network, normalizer, schedule, adaptor)
    _strict_load(policy.model, tensors, "model.", d)
    if policy.adaptor is not None:
        _strict_load(policy.adaptor, tensors, "adaptor.", d)
    return policy.to(device).eval()
