"""Every way a request can end, in one table: the metric ``status`` label, the gRPC code and the
HTTP status. Errors raised anywhere in the server are ``ServerError`` subclasses carrying their
status, so each transport maps them with this table alone.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass


@dataclass(frozen=True)
class Outcome:
    status: str  # the ``status`` label of d3p_requests_total and the JSON error ``code``
    grpc: str  # grpc.StatusCode member name
    http: int


OUTCOMES: dict[str, Outcome] = {
    o.status: o
    for o in (
        Outcome("ok", "OK", 200),
        Outcome("invalid_argument", "INVALID_ARGUMENT", 422),
        Outcome("unsupported_media_type", "INVALID_ARGUMENT", 415),  # HTTP only: a body of another Content-Type
        Outcome("unauthenticated", "UNAUTHENTICATED", 401),
        Outcome("not_found", "NOT_FOUND", 404),
        Outcome("resource_exhausted", "RESOURCE_EXHAUSTED", 429),
        Outcome("deadline_exceeded", "DEADLINE_EXCEEDED", 504),
        Outcome("unavailable", "UNAVAILABLE", 503),  # draining
        Outcome("cancelled", "CANCELLED", 499),  # the caller went away (nobody reads the answer)
        Outcome("internal", "INTERNAL", 500),  # a failed step, a non-finite chunk, a bug
    )
}


class ServerError(Exception):
    """Base of every error the server answers with. ``status`` keys ``OUTCOMES``; ``field`` names
    the offending request field when there is one."""

    status = "internal"

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field

    @property
    def outcome(self) -> Outcome:
        return OUTCOMES[self.status]


class InvalidArgument(ServerError):
    """A request that does not fit the policy. The message starts with the field's name."""

    status = "invalid_argument"

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}", field)
        self.reason = message


class UnsupportedMediaType(ServerError):
    status = "unsupported_media_type"


class NotFound(ServerError):
    status = "not_found"


class Overloaded(ServerError):
    """Admission refused: too many requests in flight (in the frontend's count or the engine's).
    Retry after ``retry_after_s``."""

    status = "resource_exhausted"

    def __init__(self, message: str, retry_after_s: float = 0.05):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(ServerError):
    status = "deadline_exceeded"


class Unavailable(ServerError):
    """The server is draining (SIGTERM) and takes no new requests."""

    status = "unavailable"


class Cancelled(ServerError):
    """The engine dropped a row its caller had cancelled (the caller is gone; nobody sees this)."""

    status = "cancelled"


class Internal(ServerError):
    """A step that failed, or a chunk that is not finite: the message says which, and is sent."""

    status = "internal"


# The error class of each status that travels as an answer (the engine sends the status).
BY_STATUS: dict[str, type[ServerError]] = {
    c.status: c for c in (InvalidArgument, UnsupportedMediaType, NotFound, Overloaded, DeadlineExceeded, Unavailable, Cancelled, Internal)
}


def error_from(status: str, message: str, field: str = "") -> ServerError:
    """The exception an answer's status names (an unknown status is Internal)."""
    cls = BY_STATUS.get(status, Internal)
    if cls is InvalidArgument:
        return InvalidArgument(field or "request", message)
    return cls(message)


def outcome_of(error: BaseException | None) -> str:
    """The ``status`` label of an answer: ok, the error's own status, cancelled, or internal."""
    if error is None:
        return "ok"
    if isinstance(error, asyncio.CancelledError):
        return "cancelled"
    if isinstance(error, ServerError):
        return error.status
    return "internal"  # not a ServerError: a bug, answered without its details


def public_message(error: BaseException) -> str:
    """What the client is told: a ServerError's own message; for anything else only that it failed."""
    return str(error) if isinstance(error, ServerError) else "internal error"
