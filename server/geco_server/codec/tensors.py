"""The one tensor codec of every transport: limits, the refusal table, and checked decoding.

``geco.v1`` gRPC tensors, Open Inference Protocol tensors (raw bytes, JSON ``data``, typed gRPC
contents) and msgpack-numpy arrays are all checked against the same limits, and every way a
tensor can be refused is one row of :class:`Refusal` (what, which error, which message): the
transports never word a tensor error themselves.

Byte lengths are compared with ``prod(shape) * itemsize`` in Python integers before anything
is decoded, and a decoded array is a read-only view of the received bytes (``np.frombuffer``),
so a shape claiming billions of elements allocates nothing.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from geco_server.runtime.errors import InvalidRequest

#: Most dimensions of any tensor a request may carry (an image batch is 4-D).
MAX_DIMS = 8
#: Largest product of a shape's non-zero dimensions: far above any real tensor, below what
#: numpy can represent. Even an empty tensor (``[0, 2**62]``) must have a shape numpy accepts
#: (found by fuzzing: numpy's reshape raised ValueError, which reached the client as a 500).
MAX_SHAPE_PRODUCT = 2**48


class Refusal(enum.Enum):
    """Every way a tensor is refused: the error each answers with, and its message."""

    TOO_MANY_DIMS = (InvalidRequest, "{what} {key!r}: {ndim} dimensions, at most {limit}")
    BAD_DIMS = (InvalidRequest, "{what} {key!r}: shape {shape} must be non-negative integers")
    SHAPE_TOO_LARGE = (InvalidRequest, "{what} {key!r}: shape {shape} is too large")
    UNSUPPORTED_DTYPE = (
        InvalidRequest,
        "{what} {key!r}: unsupported datatype {dtype!r}; use one of {allowed}",
    )
    BYTE_COUNT = (
        InvalidRequest,
        "{what} {key!r}: {got} bytes of data, but {dtype} {shape} takes {expected}",
    )
    ELEMENT_COUNT = (
        InvalidRequest,
        "{what} {key!r}: {got} elements, but shape {shape} takes {expected}",
    )
    ELEMENT_KIND = (InvalidRequest, "{what} {key!r}: {dtype} data must be {kind}")
    ELEMENT_RANGE = (InvalidRequest, "{what} {key!r}: data does not fit {dtype}: {detail}")
    NESTING = (InvalidRequest, "{what} {key!r}: data nests deeper than its shape")
    BYTES_TOO_SHORT = (
        InvalidRequest,
        "{what} {key!r}: {got} bytes cannot hold {count} BYTES elements (shape {shape})",
    )
    BYTES_LENGTH_CUT = (InvalidRequest, "{what} {key!r}: BYTES data ends inside an element length")
    BYTES_ELEMENT_CUT = (InvalidRequest, "{what} {key!r}: BYTES element runs past the data")
    BYTES_LEFT_OVER = (
        InvalidRequest,
        "{what} {key!r}: {left} bytes left over after {count} BYTES elements",
    )
    BYTES_NOT_STRINGS = (InvalidRequest, "{what} {key!r}: BYTES elements must be strings")

    def error(self, key: str, what: str = "input", **fields: Any) -> InvalidRequest:
        kind, template = self.value
        return kind(template.format(key=key, what=what, **fields), key)


def check_shape(key: str, shape: Iterable[Any], what: str = "input") -> tuple[int, ...]:
    """The declared shape as ints, refused if it has too many, negative or huge dimensions."""
    dims = list(shape)
    if len(dims) > MAX_DIMS:
        raise Refusal.TOO_MANY_DIMS.error(key, what, ndim=len(dims), limit=MAX_DIMS)
    if any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in dims):
        raise Refusal.BAD_DIMS.error(key, what, shape=dims)
    if math.prod(max(d, 1) for d in dims) > MAX_SHAPE_PRODUCT:
        raise Refusal.SHAPE_TOO_LARGE.error(key, what, shape=dims)
    return tuple(int(d) for d in dims)


def from_bytes(
    key: str,
    dtype: np.dtype[Any] | None,
    dtype_name: str,
    shape: tuple[int, ...],
    data: bytes | memoryview,
    allowed: Sequence[str],
    what: str = "input",
) -> np.ndarray:
    """A zero-copy view of ``data`` as ``dtype`` ``shape`` (``dtype`` None: not accepted)."""
    if dtype is None:
        raise Refusal.UNSUPPORTED_DTYPE.error(key, what, dtype=dtype_name, allowed=list(allowed))
    expected = math.prod(shape) * dtype.itemsize  # Python integers: never overflows
    if len(data) != expected:
        raise Refusal.BYTE_COUNT.error(
            key, what, got=len(data), dtype=dtype_name, shape=list(shape), expected=expected
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def bytes_elements(
    key: str, shape: tuple[int, ...], data: bytes | memoryview, what: str = "input"
) -> np.ndarray:
    """BYTES elements, each a 4-byte little-endian length then that many bytes."""
    count = math.prod(shape)
    view = memoryview(data)
    if count * 4 > len(view):
        raise Refusal.BYTES_TOO_SHORT.error(
            key, what, got=len(view), count=count, shape=list(shape)
        )
    items: list[bytes] = []
    offset = 0
    for _ in range(count):
        if offset + 4 > len(view):
            raise Refusal.BYTES_LENGTH_CUT.error(key, what)
        (length,) = struct.unpack_from("<I", view, offset)
        offset += 4
        if offset + length > len(view):
            raise Refusal.BYTES_ELEMENT_CUT.error(key, what)
        items.append(bytes(view[offset : offset + length]))
        offset += length
    if offset != len(view):
        raise Refusal.BYTES_LEFT_OVER.error(key, what, left=len(view) - offset, count=count)
    return object_array(items, shape)


def object_array(items: Sequence[Any], shape: tuple[int, ...]) -> np.ndarray:
    array = np.empty(len(items), dtype=object)
    array[:] = items
    return array.reshape(shape)


def flatten(key: str, values: Any, what: str = "input") -> list[Any]:
    """Nested lists (or a protobuf repeated field, or a scalar) as one flat list, row-major."""
    if isinstance(values, str | bytes) or not isinstance(values, Iterable | Sequence):
        values = [values]  # a scalar: data of a single element
    elif not isinstance(values, list | tuple):
        values = list(values)
    flat: list[Any] = []
    stack = [iter(values)]
    while stack:
        item = next(stack[-1], _END)
        if item is _END:
            stack.pop()
        elif isinstance(item, list | tuple):
            if len(stack) > MAX_DIMS:
                raise Refusal.NESTING.error(key, what)
            stack.append(iter(item))
        else:
            flat.append(item)
    return flat


_END = object()
