"""The wire codec: msgpack with numpy arrays, byte-compatible with ``openpi_client.msgpack_numpy``.

Encoding. An ``np.ndarray`` becomes the map ``{b"__ndarray__": True, b"data": <C-order bytes>,
b"dtype": dtype.str, b"shape": [dims]}`` and a numpy scalar the map ``{b"__npgeneric__": True,
b"data": item, b"dtype": dtype.str}``, with the keys as msgpack *bin* (openpi's exact form, so
stock openpi clients and servers read us and we read them). Non-contiguous arrays are sent in
C order. Everything else is plain msgpack: tuples arrive as lists, ``np.float64``/``np.str_``
as plain floats/strings (they subclass the builtins, exactly as in openpi).

Accepted dtypes: bool, int, uint, float, complex (arrays only: a complex scalar has no msgpack
form), unicode ``U``, bytes ``S``. Object, structured/void, datetime and zero-width dtypes are
refused both ways; which dtypes a *model* takes is the server validator's business.

Decoding is the security boundary and refuses, with :class:`CodecError` saying what was wrong:
payloads that are not exactly one msgpack message (garbage, truncated, trailing bytes); msgpack
extension types; containers nested more than ``max_depth`` deep (checked before descending);
array/scalar maps with missing, extra or mistyped fields; refused dtypes; shapes with negative,
non-int or more than 32 dims, or whose size does not match ``len(data)`` (compared with Python
ints before anything is allocated); arrays over ``max_array_bytes``.

Decoded arrays are zero-copy, **read-only** views over the received bytes: copy before mutating.

Structural limits (optional keywords of :func:`unpackb`, all off by default): ``max_map_len``,
``max_array_len``, ``max_str_len``, ``max_bin_len`` and ``max_ext_len`` are msgpack's own,
applied by its C decoder *while parsing*, so a map of a million keys is refused at its header
without building one entry; ``max_containers`` bounds how many lists and maps are built in all
(nested lists of lists multiply the per-container limits). A payload past any of them raises
:class:`LimitError` (a ``CodecError``) naming the limit. A server derives them from what its
model can take (``geco_server.codec.limits``).

Why not pickle: unpickling runs code chosen by the sender; msgpack only ever builds plain data.
"""

from __future__ import annotations

import math
import re
from typing import Any

import msgpack
import numpy as np

__all__ = ["CodecError", "LimitError", "decode_tree", "packb", "unpackb"]

_ARRAY_KEYS = frozenset({b"__ndarray__", b"data", b"dtype", b"shape"})
_SCALAR_KEYS = frozenset({b"__npgeneric__", b"data", b"dtype"})
_ARRAY_KINDS = "biufcUS"  # dtype.kind codes: bool, int, uint, float, complex, unicode, bytes
_SCALAR_KINDS = "biufUS"
_PLAIN = (type(None), bool, int, float, str, bytes)


class CodecError(ValueError):
    """A value that cannot be encoded, or a payload that is refused on decode."""


class LimitError(CodecError):
    """A payload past a structural limit: ``what`` (``map``, ``array``, ``str``, ``bin``,
    ``ext``, ``containers``) had ``size`` (entries, items, bytes, or containers) > ``limit``."""

    def __init__(self, what: str, size: int, limit: int) -> None:
        if what == "containers":
            message = f"more than {limit} lists and maps"
        else:
            unit = {"map": "entries", "array": "items"}.get(what, "bytes")
            message = f"{what} of {size} {unit} exceeds the limit of {limit}"
        super().__init__(message)
        self.what, self.size, self.limit = what, size, limit


#: msgpack's own message for a container or string past a ``max_*_len`` limit.
_MSGPACK_LIMIT = re.compile(r"(\d+) exceeds max_(map|array|str|bin|ext)_len\((\d+)\)")
_LIMIT_KEYS = ("max_map_len", "max_array_len", "max_str_len", "max_bin_len", "max_ext_len")


class _TooManyContainers(Exception):
    pass


def _default(obj: Any) -> Any:
    """msgpack's hook for types it does not know: numpy arrays and scalars."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ARRAY_KINDS or obj.dtype.itemsize == 0:
            raise CodecError(f"cannot encode an array of dtype {obj.dtype}")
        # tobytes() copies in C order, so strided and Fortran-order arrays arrive contiguous.
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in _SCALAR_KINDS:
            raise CodecError(f"cannot encode a numpy scalar of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise CodecError(f"cannot encode an object of type {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """Encode ``obj`` (plain data, numpy arrays and scalars, nested) as one msgpack message."""
    return msgpack.packb(obj, default=_default)


def _dtype(name: Any, kinds: str, what: str) -> np.dtype:
    if not isinstance(name, str) or len(name) > 32:
        raise CodecError(f"{what} dtype must be a short string, got {type(name).__name__}")
    try:
        dtype = np.dtype(name)
    except (TypeError, ValueError):
        raise CodecError(f"{what} dtype {name!r} is not a numpy dtype") from None
    if dtype.kind not in kinds or dtype.itemsize == 0:
        raise CodecError(f"{what} dtype {name!r} is refused (allowed kinds: {kinds})")
    return dtype


def _array(obj: dict, max_bytes: int, max_dims: int = 32) -> np.ndarray:
    if obj.keys() != _ARRAY_KEYS or obj[b"__ndarray__"] is not True:
        raise CodecError(f"ndarray map must have exactly the fields {sorted(_ARRAY_KEYS)}")
    data, shape = obj[b"data"], obj[b"shape"]
    if not isinstance(data, bytes):
        raise CodecError(f"ndarray data must be bin, got {type(data).__name__}")
    dtype = _dtype(obj[b"dtype"], _ARRAY_KINDS, "ndarray")
    ok = isinstance(shape, list) and len(shape) <= max_dims  # 32: numpy's own ndim limit (v1)
    if not ok or not all(type(d) is int and d >= 0 for d in shape):
        raise CodecError(
            f"ndarray shape must be a list of <= {max_dims} ints >= 0, got {shape!r:.80}"
        )
    expected = math.prod(shape) * dtype.itemsize  # Python ints: no overflow, no allocation
    if max(expected, len(data)) > max_bytes:
        raise CodecError(f"ndarray of {max(expected, len(data))} bytes > limit {max_bytes}")
    if expected != len(data):
        raise CodecError(f"ndarray {shape} {dtype.str} needs {expected} bytes, got {len(data)}")
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except (TypeError, ValueError) as err:
        raise CodecError(f"ndarray shape {shape} is not representable: {err}") from None


def _scalar(obj: dict) -> np.generic:
    if obj.keys() != _SCALAR_KEYS or obj[b"__npgeneric__"] is not True:
        raise CodecError(f"npgeneric map must have exactly the fields {sorted(_SCALAR_KEYS)}")
    dtype, data = _dtype(obj[b"dtype"], _ARRAY_KINDS, "npgeneric"), obj[b"data"]
    if not isinstance(data, (bool, int, float, str, bytes)):
        raise CodecError(f"npgeneric data must be a plain scalar, got {type(data).__name__}")
    try:
        return dtype.type(data)
    except (TypeError, ValueError, OverflowError) as err:
        raise CodecError(f"npgeneric {data!r:.40} does not fit dtype {dtype.str}: {err}") from None


def _walk(obj: Any, depth: int, max_depth: int, max_bytes: int, max_dims: int = 32) -> Any:
    """Turn array/scalar maps into numpy values in place; ``depth`` is that of ``obj``."""
    if isinstance(obj, _PLAIN):
        return obj
    if not isinstance(obj, (list, dict)):  # ExtType, Timestamp
        raise CodecError(f"msgpack {type(obj).__name__} values are not accepted")
    if depth > max_depth:
        raise CodecError(f"payload nests deeper than max_depth={max_depth}")
    if isinstance(obj, list):
        for i, item in enumerate(obj):
            obj[i] = _walk(item, depth + 1, max_depth, max_bytes, max_dims)
        return obj
    if b"__ndarray__" in obj:
        return _array(obj, max_bytes, max_dims)
    if b"__npgeneric__" in obj:
        return _scalar(obj)
    for key, value in obj.items():  # replacing values (not keys) while iterating is safe
        obj[key] = _walk(value, depth + 1, max_depth, max_bytes, max_dims)
    return obj


def decode_tree(
    obj: Any, *, max_depth: int = 32, max_array_bytes: int = 256 * 2**20, max_dims: int = 32
) -> Any:
    """Turn the array/scalar maps of a plain msgpack tree (from ``msgpack.unpackb`` or an
    ``Unpacker`` with ``raw=False``) into numpy values, with :func:`unpackb`'s checks."""
    return _walk(obj, 1, max_depth, max_array_bytes, max_dims)


def _counting_hooks(limit: int) -> dict[str, Any]:
    """msgpack hooks that stop the decoder once more than ``limit`` containers are built."""
    built = [0]

    def count(container: Any) -> Any:
        built[0] += 1
        if built[0] > limit:
            raise _TooManyContainers
        return container

    return {"list_hook": count, "object_hook": count}


def unpackb(
    data: bytes,
    *,
    max_depth: int = 32,
    max_array_bytes: int = 256 * 2**20,
    max_map_len: int | None = None,
    max_array_len: int | None = None,
    max_str_len: int | None = None,
    max_bin_len: int | None = None,
    max_ext_len: int | None = None,
    max_containers: int | None = None,
    read_size: int | None = None,
    max_dims: int = 32,
) -> Any:
    """Decode one msgpack-numpy message, refusing anything malformed with :class:`CodecError`.

    The ``max_*`` keywords (None: msgpack's defaults, bounded by ``len(data)``) are refused
    with :class:`LimitError` while parsing, before the container or string is built.
    ``read_size``: parse in pieces of that many bytes (msgpack's streaming ``Unpacker``), so a
    long decode in a worker thread hands the GIL back between pieces; the result is the same.
    """
    given = (max_map_len, max_array_len, max_str_len, max_bin_len, max_ext_len)
    limits: dict[str, Any] = {
        k: v for k, v in zip(_LIMIT_KEYS, given, strict=True) if v is not None
    }
    if max_containers is not None:
        limits.update(_counting_hooks(max_containers))
    options = {"raw": False, "strict_map_key": True, "use_list": True, **limits}
    try:
        # msgpack's C decoder has a fixed-size stack (StackError past ~1024 levels), so a
        # depth bomb never recurses in Python; our own walk stops at max_depth before descending.
        if read_size is None or len(data) <= read_size:
            obj = msgpack.unpackb(data, **options)
        else:
            obj = _unpack_in_pieces(data, read_size, options)
    except msgpack.ExtraData:
        raise CodecError("trailing bytes after the msgpack message") from None
    except msgpack.exceptions.StackError:
        raise CodecError(f"payload nests deeper than max_depth={max_depth}") from None
    except msgpack.OutOfData:
        raise CodecError("not a valid msgpack message: incomplete input") from None
    except _TooManyContainers:
        limit = max_containers or 0
        raise LimitError("containers", limit + 1, limit) from None
    except (ValueError, TypeError, RecursionError) as err:  # FormatError, incomplete input, ...
        raise limit_error(err) or CodecError(
            f"not a valid msgpack message: {err or type(err).__name__}"
        ) from None
    return _walk(obj, 1, max_depth, max_array_bytes, max_dims)


class _Pieces:
    """``data`` as a file msgpack's ``Unpacker`` reads ``read_size`` bytes at a time."""

    def __init__(self, data: bytes) -> None:
        self._view, self._offset = memoryview(data), 0

    def read(self, size: int) -> bytes:
        piece = self._view[self._offset : self._offset + size]
        self._offset += len(piece)
        return bytes(piece)


def _unpack_in_pieces(data: bytes, read_size: int, options: dict[str, Any]) -> Any:
    size = len(data)
    unpacker = msgpack.Unpacker(
        _Pieces(data), read_size=max(1, read_size), max_buffer_size=size, **options
    )
    obj = unpacker.unpack()
    if unpacker.tell() != size:
        raise msgpack.ExtraData(obj, b"")
    return obj


def limit_error(err: BaseException) -> LimitError | None:
    """The :class:`LimitError` that msgpack's ``err`` reports, if it is a ``max_*_len`` one."""
    found = _MSGPACK_LIMIT.fullmatch(str(err)) if isinstance(err, ValueError) else None
    if found is None:
        return None
    return LimitError(found.group(2), int(found.group(1)), int(found.group(3)))
