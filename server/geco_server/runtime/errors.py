"""Errors the server answers with, and how each maps to HTTP, gRPC and a metrics outcome.

    ServerError
    ├── InvalidRequest      400  INVALID_ARGUMENT    bad observation, parameter or encoding
    ├── PayloadTooLarge     413  INVALID_ARGUMENT    body above --max-request-bytes
    ├── BodyTimeout         408  DEADLINE_EXCEEDED   body not sent within --client-timeout-s
    ├── Unauthenticated     401  UNAUTHENTICATED     missing or wrong API key
    ├── ModelNotFound       404  NOT_FOUND           no such model in the repository
    ├── Overloaded          503  RESOURCE_EXHAUSTED  the model's queue is full (Retry-After)
    ├── Unavailable         503  UNAVAILABLE         the server is shutting down
    └── DeadlineExceeded    504  DEADLINE_EXCEEDED   the request's deadline passed while queued

Every transport turns these into its own status at one boundary; messages are written for the
client (they name the key and what was expected) and never carry a traceback. The one text form
of an error, ``"CODE: message"`` (WebSocket text frames, OIP stream errors, handshake denials),
is :meth:`ServerError.text`.
"""

from __future__ import annotations

from typing import Any


class ServerError(Exception):
    status = 500
    grpc_code = "INTERNAL"
    outcome = "error"

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.key = key

    def body(self) -> dict[str, Any]:
        error: dict[str, Any] = {"code": self.grpc_code, "message": self.message}
        if self.key is not None:
            error["key"] = self.key
        return {"error": error}

    def headers(self) -> dict[str, str]:
        return {}

    def text(self) -> str:
        """The error as one line of text: ``"INVALID_ARGUMENT: <message>"``."""
        return f"{self.grpc_code}: {self.message}"


class InvalidRequest(ServerError):
    status, grpc_code, outcome = 400, "INVALID_ARGUMENT", "invalid"


class PayloadTooLarge(InvalidRequest):
    status = 413


class BodyTimeout(InvalidRequest):
    status, grpc_code = 408, "DEADLINE_EXCEEDED"


class Unauthenticated(ServerError):
    status, grpc_code, outcome = 401, "UNAUTHENTICATED", "unauthenticated"


class ModelNotFound(ServerError):
    status, grpc_code, outcome = 404, "NOT_FOUND", "not_found"


class Overloaded(ServerError):
    status, grpc_code, outcome = 503, "RESOURCE_EXHAUSTED", "overloaded"

    def __init__(self, message: str, retry_after_s: float = 1.0) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s

    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(max(1, round(self.retry_after_s)))}


class Unavailable(ServerError):
    status, grpc_code, outcome = 503, "UNAVAILABLE", "unavailable"


class DeadlineExceeded(ServerError):
    status, grpc_code, outcome = 504, "DEADLINE_EXCEEDED", "deadline"
