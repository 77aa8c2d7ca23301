"""Body encodings of the HTTP API: msgpack-numpy (openpi's) or JSON, chosen by Content-Type.

Decoding takes the model's :class:`~geco_server.codec.limits.DecodeLimits`: a msgpack body or
frame is bounded in bytes and structure while it is parsed, a JSON body in bytes and
separators before it is (``limits.py`` says how each bound follows from the model's spec).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from geco_client import msgpack_numpy
from geco_server.codec.limits import MSGPACK_LIMITS, DecodeLimits, Limit
from geco_server.codec.tensors import MAX_DIMS
from geco_server.runtime.errors import InvalidRequest

#: Bytes the msgpack decoder parses at a time in a large message (``offload.READ_SIZE``).
READ_SIZE = 64 * 1024

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
MSGPACK = "application/msgpack"


def is_msgpack(content_type: str | None) -> bool:
    if not content_type:
        return False
    return content_type.split(";")[0].strip().lower() in MSGPACK_TYPES


def decode_frame(data: bytes, what: str = "frame", limits: DecodeLimits | None = None) -> Any:
    """A msgpack-numpy message (a WebSocket frame, an HTTP msgpack body), or a 400 saying why.

    With ``limits`` (the model's): the message's bytes and structure are bounded by what the
    model can take (``limits.py``), the structure *while* parsing, in pieces of ``READ_SIZE``
    bytes when it is large (so a worker thread decoding it hands the GIL back between them).
    """
    # The one tensor codec's dimension cap, on msgpack arrays as on every other transport's.
    options: dict[str, Any] = {"max_dims": MAX_DIMS}
    if limits is not None:
        if len(data) > limits.msgpack_bytes:
            raise limits.body_cap(msgpack=True, what=what).error(len(data))
        options |= {**limits.msgpack(), "read_size": READ_SIZE}
    try:
        return msgpack_numpy.unpackb(data, **options)
    except msgpack_numpy.LimitError as exc:
        model = limits.model if limits is not None else None
        raise MSGPACK_LIMITS[exc.what].error(what, exc.size, exc.limit, model) from None
    except msgpack_numpy.CodecError as exc:
        raise InvalidRequest(f"{what} is not valid msgpack-numpy: {exc}") from exc


def count_separators(text: bytes) -> int:
    """``,`` ``[`` and ``{`` in ``text``, counted at C speed: every JSON value but the first of
    each container follows a comma, and every container opens with a bracket."""
    return text.count(b",") + text.count(b"[") + text.count(b"{")


def check_json(
    text: bytes, what: str, max_bytes: int, max_separators: int, model: str | None
) -> None:
    """Refuse JSON ``text`` over ``max_bytes`` or ``max_separators``, before parsing it."""
    if len(text) > max_bytes:
        raise Limit.BYTES.error(what, len(text), max_bytes, model)
    separators = count_separators(text)
    if separators > max_separators:
        raise Limit.SEPARATORS.error(what, separators, max_separators, model)


def loads(text: bytes | str, what: str = "body") -> Any:
    """``json.loads``, every failure a 400 naming ``what``."""
    try:
        return json.loads(text)
    except RecursionError as exc:
        raise InvalidRequest(f"{what} is nested too deeply") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidRequest(f"{what} is not valid JSON: {exc}") from exc
    except ValueError as exc:  # an integer of more than 4300 digits
        raise InvalidRequest(f"{what} is not valid JSON: {exc}") from exc


def decode_body(body: bytes, content_type: str | None, limits: DecodeLimits | None = None) -> Any:
    """An HTTP ``/v1`` body by its Content-Type; with ``limits``, bounded by the model's."""
    if is_msgpack(content_type):
        return decode_frame(body, "body", limits)
    kind = (content_type or "application/json").split(";")[0].strip().lower()
    if kind not in ("application/json", "text/json", ""):
        raise InvalidRequest(
            f"unsupported Content-Type {content_type!r}; "
            "use application/json or application/msgpack"
        )
    if limits is not None:
        check_json(body, "body", limits.json_bytes, limits.json_separators, limits.model)
    return loads(body)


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
