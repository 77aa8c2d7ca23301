"""What the remote policy needs of a transport, and the helpers all three share."""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import numpy as np

from geco_client import msgpack_numpy
from geco_client.errors import ServerError, ServerUnavailable
from geco_client.wire import PARAMETER_KEYS as PARAMETER_KEYS  # the transports' import

T = TypeVar("T")


class Dropped(ServerUnavailable):
    """The connection broke before the reply: the request may be sent again on a new one."""


class Transport(abc.ABC):
    """One connection to a server. ``call`` after a timeout or a drop needs ``open`` again."""

    url: str

    @property
    @abc.abstractmethod
    def is_open(self) -> bool: ...

    @abc.abstractmethod
    def open(self, timeout_s: float) -> dict[str, Any]:
        """Connect and return the model's metadata; ``ServerUnavailable`` if unreachable."""

    @abc.abstractmethod
    def call(self, request: Mapping[str, Any], timeout_s: float) -> Mapping[str, Any]:
        """One request, one raw reply. ``RequestTimeout`` (closing the connection, so that a
        late reply can never answer a later request), ``Dropped``, or the server's error."""

    @abc.abstractmethod
    def close(self) -> None: ...


def with_backoff(
    attempt: Callable[[float], T],
    within_s: float,
    what: str,
    first_delay_s: float = 0.05,
    max_delay_s: float = 1.0,
) -> T:
    """``attempt(remaining_s)`` until it stops raising ``ServerUnavailable`` or ``within_s``
    passes (exponential backoff between tries); then the last error, saying how long we tried."""
    deadline = time.monotonic() + within_s
    delay = first_delay_s
    while True:
        remaining = deadline - time.monotonic()
        try:
            return attempt(max(remaining, 0.01))
        except ServerUnavailable as exc:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ServerUnavailable(
                    f"{what}: not reachable within {within_s:g} s: {exc.message}"
                ) from exc
            time.sleep(min(delay, remaining))
            delay = min(delay * 2, max_delay_s)


def parse_error_text(text: str) -> tuple[str, str]:
    """``"INVALID_ARGUMENT: message"`` (our WebSocket error frames) → (code, message)."""
    head, sep, rest = text.partition(": ")
    if sep and head.isupper() and head.replace("_", "").isalpha():
        return head, rest.strip()
    return "INTERNAL", text.strip()


def decode_reply(url: str, data: bytes) -> dict[str, Any]:
    """A msgpack-numpy reply body as a map, or ``ServerError`` saying what it was instead."""
    try:
        decoded = msgpack_numpy.unpackb(data)
    except msgpack_numpy.CodecError as exc:
        raise ServerError(f"{url}: undecodable reply: {exc}") from None
    if not isinstance(decoded, dict):
        raise ServerError(f"{url}: reply is a {type(decoded).__name__}, not a map")
    return decoded


def normalize_reply(raw: Mapping[str, Any]) -> dict[str, Any]:
    """The reply every transport returns: the same keys, numpy arrays and Python scalars."""
    server = raw.get("server_timing") or {}
    reply: dict[str, Any] = {
        "actions": np.array(raw["actions"], dtype=np.float32),  # a writable copy
        "nfe": int(raw["nfe"]),
        "ood_score": float(raw["ood_score"]),
        "ood": bool(raw["ood"]),
        "converged": bool(raw["converged"]),
        # A server without warm starts leaves it out: none of its calls was warm.
        "warm_started": bool(raw.get("warm_started", False)),
        "model": str(raw["model"]),
        "version": str(raw["version"]),
        "seed": int(raw["seed"]),
        "queue_ms": float(raw["queue_ms"]),
        "policy_timing": {"infer_ms": float(raw["policy_timing"]["infer_ms"])},
        "server_timing": {
            "infer_ms": float(server["infer_ms"]),
            "queue_ms": float(server.get("queue_ms", raw["queue_ms"])),
        },
    }
    if "residual_norms" in raw:
        reply["residual_norms"] = np.asarray(raw["residual_norms"], dtype=np.float64)
    return reply
