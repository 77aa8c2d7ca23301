"""``Actions.data``: a ``list[TimedAction]`` pickle, written opcode by opcode.

The stream has one fixed shape and names exactly two globals: the client's own
``<helpers>.TimedAction`` (the module its ``RemotePolicyConfig`` came from) and
``torch.tensor``. Each element is ``TimedAction`` with ``timestamp`` (float), ``timestep``
(int) and ``action``: ``torch.tensor([a_0, …, a_{D-1}])``, a 1-D float32 CPU tensor on the
client, as LeRobot's server sends. No object is pickled here, so nothing of ours can leak into
the stream, and the server needs neither lerobot nor torch to write it. Protocol 2 opcodes.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

_PROTO = b"\x80\x02"
_MARK, _STOP = b"(", b"."
_EMPTY_LIST, _EMPTY_DICT, _EMPTY_TUPLE = b"]", b"}", b")"
_APPENDS, _SETITEMS, _BUILD, _REDUCE, _NEWOBJ = b"e", b"u", b"b", b"R", b"\x81"
_LIST, _TUPLE1 = b"l", b"\x85"
_BINPUT, _BINGET = b"q", b"h"


def _text(value: str) -> bytes:
    raw = value.encode("utf-8")
    return b"X" + struct.pack("<I", len(raw)) + raw  # BINUNICODE


def _float(value: float) -> bytes:
    return b"G" + struct.pack(">d", value)  # BINFLOAT


def _int(value: int) -> bytes:
    if -(2**31) <= value < 2**31:
        return b"J" + struct.pack("<i", value)  # BININT
    raw = value.to_bytes((value.bit_length() + 8) // 8, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw  # LONG1


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode("ascii") + b"\n" + name.encode("ascii") + b"\n"


def _floats(values: np.ndarray) -> np.ndarray:
    """``BINFLOAT`` of every element: ``[..., 9]`` bytes (``G`` and the big-endian double)."""
    out = np.empty((*values.shape, 9), dtype=np.uint8)
    out[..., 0] = ord("G")
    out[..., 1:] = (
        np.ascontiguousarray(values, dtype=">f8").view(np.uint8).reshape(*values.shape, 8)
    )
    return out


def timed_actions(
    helpers: str, actions: np.ndarray, timesteps: Sequence[int], timestamps: Sequence[float]
) -> bytes:
    """The pickle of ``[TimedAction(timestamps[i], timesteps[i], tensor(actions[i])), …]``."""
    if actions.ndim != 2 or len(actions) != len(timesteps) or len(actions) != len(timestamps):
        raise ValueError("one timestep and timestamp per action row")
    out = [_PROTO, _EMPTY_LIST, _MARK]
    keys = (_text("timestamp"), _text("timestep"), _text("action"))
    rows = _floats(np.asarray(actions, dtype=np.float64))
    stamps = _floats(np.asarray(timestamps, dtype=np.float64))
    for i in range(len(rows)):
        # Memo 0: TimedAction, memo 1: torch.tensor (written once, then fetched).
        if i == 0:
            out += [_global(helpers, "TimedAction"), _BINPUT, b"\x00"]
        else:
            out += [_BINGET, b"\x00"]
        out += [_EMPTY_TUPLE, _NEWOBJ, _EMPTY_DICT, _MARK]
        out += [keys[0], stamps[i].tobytes(), keys[1], _int(int(timesteps[i])), keys[2]]
        if i == 0:
            out += [_global("torch", "tensor"), _BINPUT, b"\x01"]
        else:
            out += [_BINGET, b"\x01"]
        out += [_MARK, rows[i].tobytes(), _LIST, _TUPLE1, _REDUCE]
        out += [_SETITEMS, _BUILD]
    out += [_APPENDS, _STOP]
    return b"".join(out)
