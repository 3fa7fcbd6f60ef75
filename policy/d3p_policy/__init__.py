"""D3P's shared math: networks, noise schedule, the per-row DDIM step, samplers, checkpoints."""

from .checkpoint import (
    CheckpointError,
    CheckpointIncompatibleError,
    CheckpointMissingError,
    CheckpointTamperedError,
    CheckpointTruncatedError,
    load_checkpoint,
    read_manifest,
    save_checkpoint,
)
from .device import resolve_device
from .diffusion import ddim_step, ddim_transition, gaussian_log_prob
from .networks import Adaptor, AdaptorConfig, DiffusionMLP, NetworkConfig, count_parameters, next_level
from .policy import DiffusionPolicy, Normalizer, PolicySpec, check_sampler, parse_sampler
from .sampling import AdaptorStrides, ChainResult, FixedSteps, bound_next_level, sample_chain
from .schedule import NoiseSchedule

__all__ = [
    "Adaptor",
    "AdaptorConfig",
    "AdaptorStrides",
    "ChainResult",
    "CheckpointError",
    "CheckpointIncompatibleError",
    "CheckpointMissingError",
    "CheckpointTamperedError",
    "CheckpointTruncatedError",
    "DiffusionMLP",
    "DiffusionPolicy",
    "FixedSteps",
    "NetworkConfig",
    "NoiseSchedule",
    "Normalizer",
    "PolicySpec",
    "bound_next_level",
    "check_sampler",
    "count_parameters",
    "ddim_step",
    "ddim_transition",
    "gaussian_log_prob",
    "load_checkpoint",
    "next_level",
    "parse_sampler",
    "read_manifest",
    "resolve_device",
    "sample_chain",
    "save_checkpoint",
]
