"""Body encodings of the HTTP API: msgpack-numpy (openpi's) or JSON, chosen by Content-Type."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from geco_client import msgpack_numpy
from geco_server.runtime.errors import InvalidRequest

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
MSGPACK = "application/msgpack"


def is_msgpack(content_type: str | None) -> bool:
    if not content_type:
        return False
    return content_type.split(";")[0].strip().lower() in MSGPACK_TYPES


def decode_frame(data: bytes, what: str = "frame") -> Any:
    """A msgpack-numpy message (a WebSocket frame, an HTTP msgpack body), or a 400 saying why."""
    try:
        return msgpack_numpy.unpackb(data)
    except msgpack_numpy.CodecError as exc:
        raise InvalidRequest(f"{what} is not valid msgpack-numpy: {exc}") from exc


def decode_body(body: bytes, content_type: str | None) -> Any:
    if is_msgpack(content_type):
        return decode_frame(body, "body")
    kind = (content_type or "application/json").split(";")[0].strip().lower()
    if kind not in ("application/json", "text/json", ""):
        raise InvalidRequest(
            f"unsupported Content-Type {content_type!r}; "
            "use application/json or application/msgpack"
        )
    try:
        return json.loads(body)
    except RecursionError as exc:
        raise InvalidRequest("body is nested too deeply") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidRequest(f"body is not valid JSON: {exc}") from exc


def jsonable(value: Any) -> Any:
    """Arrays to nested lists, numpy scalars to Python, NaN/Inf to None (JSON has neither)."""
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def encode_json(value: Any) -> bytes:
    return json.dumps(jsonable(value), separators=(",", ":")).encode()


def encode_msgpack(value: Any) -> bytes:
    return msgpack_numpy.packb(value)
