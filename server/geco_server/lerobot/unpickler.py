"""The allow-list unpickler of LeRobot payloads: a pickle runs none of the sender's code.

:func:`load` admits exactly:

- LeRobot's ``RemotePolicyConfig`` and ``TimedObservation`` (both release lines' modules),
  mapped onto the inert holders of ``messages.py`` (lerobot is never imported);
- numpy arrays and scalars through their reconstructors in numpy 1 and 2 spellings
  (``numpy.core.multiarray._reconstruct`` / ``numpy._core.multiarray._reconstruct``, ``scalar``,
  ``numeric._frombuffer``, ``numpy.ndarray``, ``numpy.dtype``). None of them is numpy's own
  function: each is a stand-in that checks its arguments (a plain numeric dtype, a byte string
  of exactly the size the shape needs) and builds the array itself with ``np.frombuffer``, so
  numpy's ``__setstate__`` never sees the sender's state;
- the opcodes of builtin containers and scalars (they name no global), and protocol 2's
  ``bytes`` (``_codecs.encode(text, "latin1")``, checked to be exactly that).

Anything else is refused with :class:`RefusedPickle` (INVALID_ARGUMENT, counted by
``reason``): any other global (``os``, ``subprocess``, ``builtins``, ``torch``'s tensor and
storage rebuilders, ``torch.storage._load_from_bytes`` — a nested unrestricted load — …), a
persistent id, an extension code, and any stream that fails to decode.
"""

from __future__ import annotations

import io
import math
import pickle
import pickletools
import struct
from typing import Any

import numpy as np

from geco_server.lerobot.messages import HELPERS_MODULES, MESSAGE_CLASSES, Inert
from geco_server.runtime.errors import InvalidRequest

#: Why a pickle was refused: the ``reason`` label of ``geco_lerobot_refused_pickles_total``.
REASONS = ("global", "persistent_id", "malformed", "type", "too_large")

#: The numeric dtypes an array or scalar may have (no object, string, void or structured).
DTYPES = frozenset(
    np.dtype(code).str[1:]
    for code in ("?", "i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8", "f2", "f4", "f8")
)
MAX_NDIM = 4
#: Opcodes one payload may hold. A stock observation or setup has a few hundred (big arrays are
#: one opcode each); the bound keeps a crafted dict of colliding keys from costing seconds.
MAX_OPCODES = 10_000
#: Opcodes no LeRobot payload has: persistent ids, the extension registry, protocol 0/1 calls
#: and out-of-band buffers.
REFUSED_OPCODES = {
    "PERSID": "persistent_id",
    "BINPERSID": "persistent_id",
    "EXT1": "global",
    "EXT2": "global",
    "EXT4": "global",
    "INST": "global",
    "OBJ": "global",
    "NEXT_BUFFER": "malformed",
    "READONLY_BUFFER": "malformed",
}
MEMO_PUTS = ("PUT", "BINPUT", "LONG_BINPUT")


class RefusedPickle(InvalidRequest):
    """A payload the allow-list unpickler does not admit; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, message: str, key: str | None = None) -> None:
        super().__init__(message, key=key)
        self.reason = reason


class _NdarrayType:
    """What ``numpy.ndarray`` resolves to: a token ``_reconstruct`` accepts, not the class."""


NDARRAY = _NdarrayType()


class PickledDtype:
    """``numpy.dtype(spec, align, copy)`` of a plain numeric dtype; its state may only set
    the byte order."""

    def __init__(self, spec: Any, align: Any = False, copy: Any = True) -> None:
        if not isinstance(spec, str) or spec.lstrip("<>|=") not in DTYPES:
            raise RefusedPickle("type", f"dtype {spec!r} is not a plain numeric dtype")
        self.dtype = np.dtype(spec)

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) < 2 or state[1] not in ("<", ">", "|", "="):
            raise RefusedPickle("type", "a dtype's pickled state is not a plain byte order")
        if any(item is not None for item in state[2:5]):
            raise RefusedPickle("type", "structured dtypes are not accepted")
        if state[1] in ("<", ">"):
            self.dtype = self.dtype.newbyteorder(state[1])


class PickledArray:
    """``_reconstruct(ndarray, (0,), b'b')`` then ``__setstate__``: the array built here."""

    def __init__(self) -> None:
        self.array: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) != 5:
            raise RefusedPickle("type", "an array's pickled state is not (version, shape, …)")
        _, shape, dtype, fortran, raw = state
        self.array = _array(raw, dtype, shape, "F" if fortran else "C")


def _shape(shape: Any) -> tuple[int, ...]:
    if (
        not isinstance(shape, tuple)
        or len(shape) > MAX_NDIM
        or not all(type(n) is int and 0 <= n < 2**31 for n in shape)
    ):
        raise RefusedPickle("type", f"an array's shape must be ≤ {MAX_NDIM} sizes, got {shape!r}")
    return shape


def _array(raw: Any, dtype: Any, shape: Any, order: str) -> np.ndarray:
    if not isinstance(dtype, PickledDtype):
        raise RefusedPickle("type", "an array's dtype was not pickled as numpy.dtype")
    dims = _shape(shape)
    if not isinstance(raw, bytes | bytearray):
        raise RefusedPickle("type", "an array's data must be bytes (no object arrays)")
    size = math.prod(dims) * dtype.dtype.itemsize
    if len(raw) != size:
        raise RefusedPickle("type", f"an array of shape {dims} needs {size} bytes, got {len(raw)}")
    flat = np.frombuffer(bytes(raw), dtype=dtype.dtype)
    return flat.reshape(dims, order="F" if order == "F" else "C").astype(
        dtype.dtype.newbyteorder("="), copy=True
    )


def _reconstruct(cls: Any, shape: Any, typecode: Any) -> PickledArray:
    if cls is not NDARRAY or shape != (0,) or typecode not in (b"b", "b"):
        raise RefusedPickle("type", "numpy's _reconstruct is accepted for a plain ndarray only")
    return PickledArray()


def _scalar(dtype: Any, raw: Any = None) -> np.generic:
    if not isinstance(dtype, PickledDtype) or not isinstance(raw, bytes):
        raise RefusedPickle("type", "a numpy scalar must be a numeric dtype and its bytes")
    if len(raw) != dtype.dtype.itemsize:
        raise RefusedPickle("type", "a numpy scalar's bytes do not match its dtype")
    value: np.generic = np.frombuffer(raw, dtype=dtype.dtype)[0]
    return value


def _latin1(text: Any, encoding: Any = "latin1") -> bytes:
    """Protocol 2's spelling of ``bytes``: ``_codecs.encode(text, "latin1")``, nothing else."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise RefusedPickle("type", "_codecs.encode is accepted for protocol 2's bytes only")
    return text.encode("latin-1")


def _frombuffer(buffer: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    return _array(buffer, dtype, shape, "F" if order == "F" else "C")


_NUMPY: dict[str, Any] = {
    "multiarray._reconstruct": _reconstruct,
    "multiarray.scalar": _scalar,
    "numeric._frombuffer": _frombuffer,
}
ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): NDARRAY,
    ("numpy", "dtype"): PickledDtype,
    ("_codecs", "encode"): _latin1,
}
for _prefix in ("numpy.core", "numpy._core"):
    for _path, _stand_in in _NUMPY.items():
        _module, _name = _path.split(".")
        ALLOWED[(f"{_prefix}.{_module}", _name)] = _stand_in
for _helpers in HELPERS_MODULES:
    for _name, _cls in MESSAGE_CLASSES.items():
        ALLOWED[(_helpers, _name)] = _cls


class _AllowListUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes) -> None:
        super().__init__(io.BytesIO(data))
        self.helpers: str | None = None  # the LeRobot module the message classes came from

    def find_class(self, module: str, name: str) -> Any:
        target = ALLOWED.get((module, name))
        if target is None:
            raise RefusedPickle("global", f"the pickle names {module}.{name}, which is refused")
        if module in HELPERS_MODULES:
            if self.helpers not in (None, module):
                raise RefusedPickle("global", "the pickle mixes two LeRobot layouts")
            self.helpers = module
        return target

    def persistent_load(self, pid: Any) -> Any:
        raise RefusedPickle("persistent_id", "persistent ids are refused")


# How an opcode's argument is laid out: a fixed size, one or two newline-terminated lines
# (GLOBAL and INST: two), or a little-endian length then that many bytes.
_FIXED, _LINE, _PAIR, _SIZED = range(4)
# What else the scan does at an opcode: nothing, check a memo index, stop, refuse.
_PLAIN, _MEMO, _STOP, _REFUSE = range(4)
_LENGTHS = {
    pickletools.TAKEN_FROM_ARGUMENT1: struct.Struct("<B"),
    pickletools.TAKEN_FROM_ARGUMENT4: struct.Struct("<i"),
    pickletools.TAKEN_FROM_ARGUMENT4U: struct.Struct("<I"),
    pickletools.TAKEN_FROM_ARGUMENT8U: struct.Struct("<Q"),
}
_MEMO_INDEX = {"BINPUT": struct.Struct("<B"), "LONG_BINPUT": struct.Struct("<I")}
_Entry = tuple[int, Any, int, str]


def _entry(op: pickletools.OpcodeInfo) -> _Entry:
    n = op.arg.n if op.arg else 0
    arg: Any  # the fixed size, or the length's struct
    if op.name in ("GLOBAL", "INST"):
        kind, arg = _PAIR, None
    elif n == pickletools.UP_TO_NEWLINE:
        kind, arg = _LINE, None
    elif n < 0:
        kind, arg = _SIZED, _LENGTHS[n]
    else:
        kind, arg = _FIXED, n
    if op.name in REFUSED_OPCODES:
        flag = _REFUSE
    elif op.name in MEMO_PUTS:
        flag = _MEMO
    else:
        flag = _STOP if op.name == "STOP" else _PLAIN
    return kind, arg, flag, op.name


#: Per opcode byte, its ``_Entry`` (None: no such opcode).
_TABLE: list[_Entry | None] = [None] * 256
for _op in pickletools.opcodes:
    _TABLE[ord(_op.code)] = _entry(_op)


def _memo_index(name: str, data: bytes, at: int, stop: int) -> int:
    if name == "PUT":
        text = data[at : stop - 1]
        return int(text) if text.isdigit() else -1
    index: int = _MEMO_INDEX[name].unpack_from(data, at)[0]
    return index


def prescan(data: bytes) -> None:
    """Walk the opcodes without running them: refuse what no LeRobot payload has, more than
    :data:`MAX_OPCODES`, and a memo index beyond the opcodes so far (the unpickler would grow
    its memo to that size: ``LONG_BINPUT 2**31`` is a 16 GiB allocation in 6 bytes).

    One table lookup per opcode and at most :data:`MAX_OPCODES` of them (a stock observation
    has a few hundred): this runs before every decode, on the path of every chunk."""
    table, at, end = _TABLE, 0, len(data)
    try:
        for count in range(1, MAX_OPCODES + 1):
            if at >= end:
                short = "is truncated" if at > end else "ends before its STOP"
                raise RefusedPickle("malformed", f"the payload {short}")
            entry = table[data[at]]
            if entry is None:
                raise RefusedPickle("malformed", f"the payload has no opcode {data[at]:#x}")
            kind, arg, flag, name = entry
            at += 1
            arg_at = at
            if kind == _FIXED:
                at += arg
            elif kind == _SIZED:
                length = arg.unpack_from(data, at)[0]
                if length < 0:
                    raise RefusedPickle("malformed", f"the payload's {name} has a negative length")
                at += arg.size + length
            else:
                for _ in range(2 if kind == _PAIR else 1):
                    line_end = data.find(b"\n", at)
                    if line_end < 0:
                        raise RefusedPickle("malformed", f"the payload's {name} has no newline")
                    at = line_end + 1
            if flag == _PLAIN:
                continue
            if flag == _REFUSE:
                raise RefusedPickle(REFUSED_OPCODES[name], f"the payload uses the {name} opcode")
            if flag == _STOP:
                return
            if at > end or not 0 <= _memo_index(name, data, arg_at, at) <= count:
                raise RefusedPickle("malformed", "the payload's memo index is out of range")
    except struct.error:
        raise RefusedPickle("malformed", "the payload is truncated") from None
    raise RefusedPickle("too_large", f"the payload has over {MAX_OPCODES} opcodes")


def load(data: bytes, expected: type[Inert]) -> tuple[Inert, str]:
    """Decode ``data`` to an instance of ``expected`` and the LeRobot module that named it.

    Raises :class:`RefusedPickle` for anything the allow-list does not admit.
    """
    prescan(data)
    unpickler = _AllowListUnpickler(data)
    try:
        obj = unpickler.load()
    except RefusedPickle:
        raise
    except Exception as exc:  # any failure of a hostile or broken stream: refused, not a crash
        raise RefusedPickle(
            "malformed", f"the payload is not a valid pickle ({type(exc).__name__})"
        ) from None
    name = next(k for k, v in MESSAGE_CLASSES.items() if v is expected)
    if type(obj) is not expected or unpickler.helpers is None:
        raise RefusedPickle("type", f"the payload is not a LeRobot {name}")
    missing = obj.missing()
    if missing:
        raise RefusedPickle("type", f"the {name} has no {', '.join(missing)}")
    return obj, unpickler.helpers


def unwrap(value: Any) -> Any:
    """A decoded value as numpy or Python: a reconstructed array out of its holder."""
    if isinstance(value, PickledArray):
        if value.array is None:
            raise RefusedPickle("type", "an array was reconstructed without its state")
        return value.array
    return value
