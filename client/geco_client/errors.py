"""The client's exception tree; every transport maps its own failures onto it at one boundary.

    ClientError
    ├── InvalidRequest        the server refused the observation or a parameter (400,
    │                         INVALID_ARGUMENT, a WebSocket text frame); ``key`` names the field
    ├── Unauthenticated       missing or wrong API key (401, UNAUTHENTICATED)
    ├── ModelNotFound         no such model on the server (404, NOT_FOUND)
    ├── Overloaded            the model's queue is full (503 + Retry-After, RESOURCE_EXHAUSTED);
    │                         ``retry_after_s`` is the server's hint when it sent one
    ├── RequestTimeout        no answer within the call's timeout, or the server's deadline
    │                         passed (504, DEADLINE_EXCEEDED); the late answer is discarded
    ├── ServerUnavailable     the server cannot be reached (still starting, restarting, gone)
    │                         or is shutting down (503, UNAVAILABLE)
    └── ServerError           anything else the server answered (500, INTERNAL)

``ClientError.code`` is the gRPC status name of the cause on every transport.
"""

from __future__ import annotations

__all__ = [
    "ClientError",
    "InvalidRequest",
    "ModelNotFound",
    "Overloaded",
    "RequestTimeout",
    "ServerError",
    "ServerUnavailable",
    "Unauthenticated",
    "error_for",
]


class ClientError(Exception):
    """Base of every error the client raises on purpose."""

    code = "UNKNOWN"

    def __init__(self, message: str, *, key: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.key = key


class InvalidRequest(ClientError):
    code = "INVALID_ARGUMENT"


class Unauthenticated(ClientError):
    code = "UNAUTHENTICATED"


class ModelNotFound(ClientError):
    code = "NOT_FOUND"


class Overloaded(ClientError):
    code = "RESOURCE_EXHAUSTED"

    def __init__(
        self, message: str, *, key: str | None = None, retry_after_s: float | None = None
    ) -> None:
        super().__init__(message, key=key)
        self.retry_after_s = retry_after_s


class RequestTimeout(ClientError, TimeoutError):
    code = "DEADLINE_EXCEEDED"


class ServerUnavailable(ClientError, ConnectionError):
    code = "UNAVAILABLE"


class ServerError(ClientError):
    code = "INTERNAL"


_BY_CODE: dict[str, type[ClientError]] = {
    cls.code: cls
    for cls in (
        InvalidRequest,
        Unauthenticated,
        ModelNotFound,
        Overloaded,
        RequestTimeout,
        ServerUnavailable,
    )
}


def error_for(
    code: str, message: str, *, key: str | None = None, retry_after_s: float | None = None
) -> ClientError:
    """The typed error of a server status name (``INVALID_ARGUMENT``, …); unknown: ServerError."""
    cls = _BY_CODE.get(code, ServerError)
    if cls is Overloaded:
        return Overloaded(message, key=key, retry_after_s=retry_after_s)
    error = cls(message, key=key)
    if cls is ServerError and code not in ("INTERNAL", "UNKNOWN"):
        error.message = f"{code}: {message}"
    return error
