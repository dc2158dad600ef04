"""The gateway's errors (on top of egoavatar.errors) and the one mapping of domain errors to HTTP and gRPC codes."""

from __future__ import annotations

import grpc

from egoavatar.errors import ArtifactError, DependencyMissingError, EgoAvatarError, InvalidInputError, NotFoundError


class UnauthenticatedError(EgoAvatarError):
    """No API token, or one that the operator did not configure."""


class RateLimitedError(EgoAvatarError):
    """The token's request budget is spent for now."""

    def __init__(self, message: str, retry_after_s: float):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class RequestTimeoutError(InvalidInputError):
    """The client stopped sending its request body (a stalled or too slow upload)."""


class PayloadTooLargeError(InvalidInputError):
    """An upload or a frame over the configured size limit."""


class UnsupportedMediaError(InvalidInputError):
    """Not a video, or a container / codec the gateway does not take."""


class ConflictError(InvalidInputError):
    """The resource exists but is not in a state that allows this (e.g. a result of an unfinished job)."""


class UnavailableError(EgoAvatarError):
    """The gateway is shutting down, over capacity, or cannot reach Redis."""


# (error class, HTTP status, gRPC status, code string); the first isinstance match wins
STATUS: tuple[tuple[type[BaseException], int, grpc.StatusCode, str], ...] = (
    (UnauthenticatedError, 401, grpc.StatusCode.UNAUTHENTICATED, "unauthenticated"),
    (RateLimitedError, 429, grpc.StatusCode.RESOURCE_EXHAUSTED, "rate_limited"),
    (RequestTimeoutError, 408, grpc.StatusCode.DEADLINE_EXCEEDED, "timeout"),
    (PayloadTooLargeError, 413, grpc.StatusCode.RESOURCE_EXHAUSTED, "too_large"),
    (UnsupportedMediaError, 415, grpc.StatusCode.INVALID_ARGUMENT, "unsupported_media"),
    (NotFoundError, 404, grpc.StatusCode.NOT_FOUND, "not_found"),
    (ConflictError, 409, grpc.StatusCode.FAILED_PRECONDITION, "conflict"),
    (ArtifactError, 500, grpc.StatusCode.INTERNAL, "internal"),  # our own stored files are broken
    (InvalidInputError, 422, grpc.StatusCode.INVALID_ARGUMENT, "invalid_input"),
    (UnavailableError, 503, grpc.StatusCode.UNAVAILABLE, "unavailable"),
    (DependencyMissingError, 503, grpc.StatusCode.UNAVAILABLE, "unavailable"),
    (EgoAvatarError, 500, grpc.StatusCode.INTERNAL, "internal"),
)


def status_of(exc: BaseException) -> tuple[int, grpc.StatusCode, str]:
    """(HTTP status, gRPC status, code) of an exception; anything unexpected is internal."""
    for cls, http, rpc, code in STATUS:
        if isinstance(exc, cls):
            return http, rpc, code
    return 500, grpc.StatusCode.INTERNAL, "internal"
