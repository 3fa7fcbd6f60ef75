"""What the client returns and raises. Plain dataclasses: no protobuf or HTTP types leak out."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str


@dataclass(frozen=True)
class PolicyInfo:
    name: str
    task: str
    observation: tuple[TensorSpec, ...]
    action: TensorSpec
    act_steps: int
    num_levels: int
    has_adaptor: bool
    adaptor_trained: bool
    default_mode: str
    checkpoint_digest: str
    description: str = ""
    is_default: bool = False


@dataclass(frozen=True)
class Timing:
    queue_ms: float  # server: arrival → first denoising step
    compute_ms: float  # server: first step → last
    total_ms: float  # server: arrival → answer


@dataclass(frozen=True)
class ActResult:
    actions: np.ndarray  # (Tp, Da) float32; execute the first act_steps rows
    nfe: int
    levels: tuple[int, ...]
    timing: Timing
    latency_ms: float  # measured by the client, send → receive
    policy: str
    mode: str
    act_steps: int
    checkpoint_digest: str
    request_id: str
    attempts: int = 1  # tries it took (retries on UNAVAILABLE)
    extra: dict = field(default_factory=dict)
    nfe_cap: int = 0  # the cap the server's latency objective applied to this chain's NFE (0 = none)


class ClientError(Exception):
    """Base of every error the client raises."""


class InvalidInput(ClientError):
    """The observation or options do not fit the policy (checked locally or by the server)."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


class PolicyNotFound(ClientError):
    pass


class Overloaded(ClientError):
    """The server refused admission (RESOURCE_EXHAUSTED / 429); retry after ``retry_after_s``."""

    def __init__(self, message: str, retry_after_s: float | None = None):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(ClientError):
    pass


class Unavailable(ClientError):
    """The server could not be reached (or is draining) after every retry."""


class Unauthenticated(ClientError):
    pass


class ServerError(ClientError):
    pass
