"""The msgpack-numpy wire codec: round trips, openpi interop, and what decoding refuses."""

from __future__ import annotations

import time
import tracemalloc
from typing import Any

import msgpack
import numpy as np
import pytest

from geco_client.msgpack_numpy import CodecError, packb, unpackb

openpi = pytest.importorskip("openpi_client.msgpack_numpy")


def assert_same(got: Any, want: Any) -> None:
    """Equal values *and* equal types, dtypes and shapes, recursively."""
    assert type(got) is type(want), (type(got), type(want))
    if isinstance(want, np.ndarray):
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    elif isinstance(want, np.generic):
        assert got.dtype == want.dtype and got == want
    elif isinstance(want, dict):
        assert list(got) == list(want)
        for key in want:
            assert_same(got[key], want[key])
    elif isinstance(want, list):
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert_same(g, w)
    else:
        assert got == want


_grid = np.arange(24, dtype=np.float32).reshape(4, 6)
_int64 = np.array([np.iinfo(np.int64).min, 0, np.iinfo(np.int64).max])
_libero_obs = {
    "observation/image": np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8),
    "observation/wrist_image": np.zeros((224, 224, 3), dtype=np.uint8),
    "observation/state": np.linspace(-1, 1, 8),
    "prompt": "pick up the black bowl",
}

# (label, value sent, value expected back). openpi-compatible rows: both codecs must agree.
ROUND_TRIPS = [
    ("float32 2-D", _grid, _grid),
    ("float64 1-D", np.linspace(0, 1, 7), np.linspace(0, 1, 7)),
    ("uint8 image", _libero_obs["observation/image"], _libero_obs["observation/image"]),
    ("int64 with extremes", _int64, _int64),
    ("bool", np.array([[True, False], [False, True]]), np.array([[True, False], [False, True]])),
    ("big-endian float64", np.arange(3, dtype=">f8"), np.arange(3, dtype=">f8")),
    ("0-d array", np.array(3.5, dtype=np.float32), np.array(3.5, dtype=np.float32)),
    ("empty array", np.zeros((0, 3), dtype=np.float32), np.zeros((0, 3), dtype=np.float32)),
    ("transposed (non-contiguous)", _grid.T, np.ascontiguousarray(_grid.T)),
    ("strided slice", _grid[::2, 1::3], np.ascontiguousarray(_grid[::2, 1::3])),
    ("Fortran order", np.asfortranarray(_grid), _grid),
    ("numpy float32 scalar", np.float32(1.5), np.float32(1.5)),
    ("numpy int64 scalar", np.int64(-7), np.int64(-7)),
    ("numpy bool scalar", np.bool_(True), np.bool_(True)),
    ("numpy float64 scalar is a plain float (subclass)", np.float64(2.25), 2.25),
    ("unicode string array", np.array(["ab", "cdé"]), np.array(["ab", "cdé"])),
    ("bytes string array", np.array([b"ab", b"c"]), np.array([b"ab", b"c"])),
    ("plain bytes", b"\x00\xff\x10", b"\x00\xff\x10"),
    ("plain scalars", {"a": None, "b": True, "c": -3, "d": 0.5, "e": "x"}, None),
    ("tuple comes back as a list", (1, np.int8(2)), [1, np.int8(2)]),
    ("nested dicts and lists of arrays", {"x": [{"y": _grid}, [np.arange(3)]], "n": 1}, None),
    ("LIBERO-style observation", _libero_obs, _libero_obs),
]
ROUND_TRIPS = [(label, sent, sent if want is None else want) for label, sent, want in ROUND_TRIPS]


def _ids(rows: list) -> list[str]:
    return [row[0] for row in rows]


@pytest.mark.parametrize(("label", "sent", "want"), ROUND_TRIPS, ids=_ids(ROUND_TRIPS))
def test_round_trip(label: str, sent: Any, want: Any) -> None:
    assert_same(unpackb(packb(sent)), want)


@pytest.mark.parametrize(("label", "sent", "want"), ROUND_TRIPS, ids=_ids(ROUND_TRIPS))
def test_openpi_interop_is_byte_identical(label: str, sent: Any, want: Any) -> None:
    ours = packb(sent)
    assert ours == openpi.packb(sent)
    assert_same(openpi.unpackb(ours), want)  # they read us ...
    assert_same(unpackb(openpi.packb(sent)), want)  # ... and we read them


def test_openpi_reference_hex_dump() -> None:
    """The 132-byte frame from the openpi protocol reference (§4)."""
    obj = {"actions": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.float32(1.5)}
    obj["prompt"] = "hi"
    frame = packb(obj)
    assert len(frame) == 132
    assert frame.startswith(b"\x83\xa7actions\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4\x18")
    assert frame.endswith(b"\xa6prompt\xa2hi")


def test_complex_arrays_round_trip_though_openpi_refuses_to_send_them() -> None:
    z = np.array([1 + 2j, -3j], dtype=np.complex64)
    assert_same(unpackb(packb(z)), z)
    with pytest.raises(CodecError, match="complex"):
        packb(np.complex64(1j))  # item() is a Python complex: msgpack has no form for it


def test_decoded_arrays_are_read_only_views() -> None:
    got = unpackb(packb({"a": _grid}))["a"]
    assert not got.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        got[0, 0] = 1.0
    copy = got.copy()
    copy[0, 0] = 1.0  # a copy is the caller's to mutate


def _ndarray_map(**override: Any) -> dict:
    fields = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [2]}
    fields.update({k.encode(): v for k, v in override.items()})
    return {k: v for k, v in fields.items() if v is not _DROP}


_DROP = object()


def _frame(obj: Any) -> bytes:
    return msgpack.packb(obj)


def _nested_lists(depth: int) -> bytes:
    return b"\x91" * depth + b"\xc0"  # fixarray(1) x depth, then nil


# (label, payload, unpackb kwargs, message pattern)
REFUSALS = [
    ("garbage bytes", b"\xc1\x00\xff", {}, "not a valid msgpack"),
    ("empty frame", b"", {}, "not a valid msgpack"),
    ("truncated frame", packb({"a": _grid})[:-5], {}, "not a valid msgpack"),
    ("trailing bytes", packb({"a": 1}) + b"\x00", {}, "trailing bytes"),
    ("depth bomb 100k lists deep", _nested_lists(100_000), {}, "deeper"),
    ("depth bomb 100k maps deep", b"\x81\xa1k" * 100_000 + b"\xc0", {}, "deeper"),
    ("one level past max_depth", _nested_lists(9), {"max_depth": 8}, "max_depth=8"),
    ("int map key", b"\x81\x01\x02", {}, "not a valid msgpack"),
    ("msgpack ext type", msgpack.packb(msgpack.ExtType(5, b"x")), {}, "ExtType"),
    ("msgpack timestamp", msgpack.packb(msgpack.Timestamp(1)), {}, "Timestamp"),
    ("object dtype", _frame(_ndarray_map(dtype="|O")), {}, "refused"),
    ("structured dtype", _frame(_ndarray_map(dtype="f4,i4")), {}, "refused"),
    ("void dtype", _frame(_ndarray_map(dtype="|V8", shape=[1])), {}, "refused"),
    ("subarray dtype", _frame(_ndarray_map(dtype="(2,)f4", shape=[1])), {}, "refused"),
    ("datetime dtype", _frame(_ndarray_map(dtype="<M8[ns]", shape=[1])), {}, "refused"),
    ("zero-width dtype", _frame(_ndarray_map(dtype="<U0")), {}, "refused"),
    ("not a dtype", _frame(_ndarray_map(dtype="float33")), {}, "not a numpy dtype"),
    ("dtype not a string", _frame(_ndarray_map(dtype=4)), {}, "dtype must be"),
    ("negative dim", _frame(_ndarray_map(shape=[-2])), {}, "ints >= 0"),
    ("float dim", _frame(_ndarray_map(shape=[2.0])), {}, "ints >= 0"),
    ("bool dim", _frame(_ndarray_map(shape=[True, 2])), {}, "ints >= 0"),
    ("shape not a list", _frame(_ndarray_map(shape=2)), {}, "shape must be a list"),
    ("33 dims", _frame(_ndarray_map(shape=[1] * 33)), {}, "<= 32"),
    ("shape/data mismatch", _frame(_ndarray_map(shape=[3])), {}, "needs 12 bytes, got 8"),
    ("huge shape, tiny data", _frame(_ndarray_map(shape=[2**40, 2**40])), {}, "bytes > limit"),
    (
        "array over max_array_bytes",
        packb(np.zeros(512, np.float32)),
        {"max_array_bytes": 1024},
        "> limit 1024",
    ),
    ("missing ndarray field", _frame(_ndarray_map(shape=_DROP)), {}, "exactly the fields"),
    ("extra ndarray field", _frame(_ndarray_map(order="C")), {}, "exactly the fields"),
    ("__ndarray__ not True", _frame(_ndarray_map(__ndarray__=1)), {}, "exactly the fields"),
    ("data not bin", _frame(_ndarray_map(data="\0" * 8)), {}, "data must be bin"),
    ("npgeneric missing dtype", _frame({b"__npgeneric__": True, b"data": 1}), {}, "fields"),
    (
        "npgeneric data a list",
        _frame({b"__npgeneric__": True, b"data": [1], b"dtype": "<i8"}),
        {},
        "plain scalar",
    ),
    (
        "npgeneric out of range",
        _frame({b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}),
        {},
        "does not fit",
    ),
    (
        "npgeneric object dtype",
        _frame({b"__npgeneric__": True, b"data": 1, b"dtype": "|O"}),
        {},
        "refused",
    ),
]


@pytest.mark.parametrize(("label", "payload", "kwargs", "match"), REFUSALS, ids=_ids(REFUSALS))
def test_refusals(label: str, payload: bytes, kwargs: dict, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        unpackb(payload, **kwargs)


def test_codec_error_is_a_value_error() -> None:
    assert issubclass(CodecError, ValueError)


def test_max_depth_is_inclusive() -> None:
    assert unpackb(_nested_lists(8), max_depth=8) == [[[[[[[[None]]]]]]]]
    assert unpackb(packb({"a": {"b": _grid}}), max_depth=3)["a"]["b"].shape == (4, 6)
    with pytest.raises(CodecError, match="deeper"):
        unpackb(packb({"a": {"b": _grid}}), max_depth=2)  # the ndarray map is the 3rd level


def test_huge_declared_shape_is_refused_fast_without_allocating() -> None:
    frame = _frame(_ndarray_map(shape=[2**31] * 4, data=b"\0" * 4))
    tracemalloc.start()
    start = time.perf_counter()
    try:
        for limit in (256 * 2**20, 2**200):  # under the limit check and past it
            with pytest.raises(CodecError):
                unpackb(frame, max_array_bytes=limit)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2**20
    assert time.perf_counter() - start < 0.5


def test_array_exactly_at_the_limit_is_accepted() -> None:
    assert unpackb(packb(np.zeros(256, np.float32)), max_array_bytes=1024).nbytes == 1024


PACK_REFUSALS = [
    ("object array", np.array([object()], dtype=object)),
    ("structured array", np.zeros(2, dtype="f4,i4")),
    ("datetime array", np.array(["2024-01-01"], dtype="M8[D]")),
    ("arbitrary object", {"a": {1, 2}}),
]


@pytest.mark.parametrize(("label", "value"), PACK_REFUSALS, ids=_ids(PACK_REFUSALS))
def test_pack_refusals(label: str, value: Any) -> None:
    with pytest.raises(CodecError, match="cannot encode"):
        packb(value)
