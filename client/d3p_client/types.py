"""What the client returns and raises. Plain dataclasses: no protobuf or HTTP types leak out."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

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
class ActOptions:
    """How one chunk is asked for; every ``act`` takes one (``options``) and/or its fields by name
    (``act(obs, mode="fixed", steps=5)``), the names overriding the options. A misspelt name is a
    TypeError that names it."""

    policy: str = ""  # the server's default when empty
    mode: str = ""  # "d3p", "fixed", "cp", "falcon" (streams only) or "" (the policy's default)
    steps: int = 0  # K for mode fixed / cp; 0 = every level (fixed), one jump (cp)
    max_nfe: int = 0  # upper bound on the chain's NFE; 0 = none
    min_nfe: int = 0  # lower bound; 0 = none
    seed: int | None = None  # seeds the initial noise; None = random
    request_id: str = ""  # echoed back; the client makes one when empty
    timeout: float | None = None  # seconds for this call; None = the client's
    falcon_epsilon: float = 0.0  # mode falcon: the reuse threshold (RMS, normalised action units)
    falcon_kappa: float = 0.0  # mode falcon: the choice's temperature; 0 = 1

    def with_(self, **overrides) -> ActOptions:
        """These options with some fields replaced; an unknown name raises TypeError naming it."""
        if not overrides:
            return self
        unknown = sorted(set(overrides) - set(self.__dataclass_fields__))
        if unknown:
            raise TypeError(f"act() got an unexpected option {unknown[0]!r}; the options are {list(self.__dataclass_fields__)}")
        return replace(self, **overrides)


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


# --- one table: the server's outcome -> the exception this client raises ------------------------
# The keys are the server's status names (d3p_requests_total's ``status``, the JSON error ``code``,
# gRPC's status code in lower case); HTTP_STATUS maps the HTTP statuses onto them. Anything else
# is a ServerError. tests/test_sdk.py checks this table against the server's.
BY_STATUS: dict[str, type[ClientError]] = {
    "invalid_argument": InvalidInput,
    "unsupported_media_type": InvalidInput,
    "not_found": PolicyNotFound,
    "resource_exhausted": Overloaded,
    "deadline_exceeded": DeadlineExceeded,
    "unavailable": Unavailable,
    "unauthenticated": Unauthenticated,
}
HTTP_STATUS: dict[int, str] = {
    422: "invalid_argument",
    415: "unsupported_media_type",
    404: "not_found",
    429: "resource_exhausted",
    504: "deadline_exceeded",
    503: "unavailable",
    401: "unauthenticated",
}


def error_for(status: str, message: str, field: str | None = None, retry_after_s: float | None = None, generic: str = "") -> ClientError:
    """The exception for an error answer with the server's ``status``; ``generic`` is the message
    of the ServerError raised for a status outside the table (default: ``message``)."""
    cls = BY_STATUS.get(status)
    if cls is InvalidInput:
        return InvalidInput(message, field or None)
    if cls is Overloaded:
        return Overloaded(message, retry_after_s)
    if cls is not None:
        return cls(message)
    return ServerError(generic or message)
