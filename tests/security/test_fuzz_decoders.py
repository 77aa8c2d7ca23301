"""Property-based fuzzing of what decodes untrusted input: the msgpack-numpy codec, the
``geco.v1`` gRPC tensor decoder, the Open Inference Protocol tensor decoder and the observation
validator (with the request splitter).

Every target must either return a well-formed value or refuse with its own error type
(``CodecError``, ``InvalidRequest``, ``ObservationError``); any other exception is a bug that
would reach a client as 500 / INTERNAL. Declared sizes must never drive allocation: decoding a
payload that claims a huge shape is checked with ``tracemalloc`` against the payload's size.

Examples per test: ``GECO_FUZZ_EXAMPLES`` (default 150, CI-sized); e.g.
``GECO_FUZZ_EXAMPLES=5000 pytest tests/security/test_fuzz_decoders.py --hypothesis-show-statistics``
for a long run.
"""

from __future__ import annotations

import contextlib
import math
import os
import tracemalloc
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from geco.errors import ObservationError
from geco.policy import GeCOPolicy
from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client import msgpack_numpy
from geco_client.msgpack_numpy import CodecError
from geco_client.proto.geco.v1 import policy_pb2
from geco_server.grpc import policy as grpc_policy
from geco_server.oip import codec as oip_codec
from geco_server.runtime.errors import InvalidRequest
from geco_server.runtime.parameters import split_request

EXAMPLES = int(os.environ.get("GECO_FUZZ_EXAMPLES", "150"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=os.environ.get("GECO_FUZZ_RANDOM") is None,  # CI: the same examples every run
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
#: Decoding any payload may allocate at most this much beyond the payload itself.
ALLOCATION_SLACK = 256 * 1024

DTYPE_NAMES = st.sampled_from(
    ["<f4", ">f8", "|u1", "<i8", "|b1", "<c8", "<U3", "|S2", "|O", "|V8", "f4,i4", "(2,)f4",
     "<M8[s]", "<m8", "|V0", "<U0", "float32", "nonsense", "", "<f16", "i" * 40]
)  # fmt: skip
HUGE_INTS = st.one_of(
    st.integers(-3, 8), st.integers(0, 2**64 - 1), st.sampled_from([2**31, 2**63 - 1, 2**64 - 1])
)  # msgpack ints stop at 2**64 - 1
SHAPES = st.lists(HUGE_INTS, max_size=40)


def _ndarray_map(dtype: Any, shape: Any, data: Any) -> dict[bytes, Any]:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


# --- msgpack-numpy ------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=512))
def test_codec_arbitrary_bytes_decode_or_refuse(payload: bytes) -> None:
    with contextlib.suppress(CodecError):
        msgpack_numpy.unpackb(payload)


@FUZZ
@given(
    dtype=DTYPE_NAMES,
    shape=st.one_of(SHAPES, st.just("3"), st.none()),
    data=st.binary(max_size=64),
)
def test_codec_array_maps_never_trust_the_declared_shape(
    dtype: str, shape: Any, data: bytes
) -> None:
    frame = msgpack.packb(_ndarray_map(dtype, shape, data))
    try:
        array = msgpack_numpy.unpackb(frame)
    except CodecError:
        return
    assert isinstance(array, np.ndarray)
    assert array.nbytes == len(data)  # what was sent, never what was claimed
    assert array.dtype.kind in "biufcUS"
    assert not array.flags.writeable


@FUZZ
@given(
    value=st.recursive(
        st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
                  st.text(max_size=8), st.binary(max_size=8)),
        lambda inner: st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=4), inner, max_size=4),
        max_leaves=40,
    ),
    cut=st.integers(0, 64),
)  # fmt: skip
def test_codec_plain_trees_round_trip_and_truncations_are_refused(value: Any, cut: int) -> None:
    frame = msgpack.packb(value)
    decoded = msgpack_numpy.unpackb(frame, max_depth=64)
    assert msgpack.packb(decoded) == frame
    if 0 < cut < len(frame):
        with pytest.raises(CodecError):
            msgpack_numpy.unpackb(frame[:-cut])


@FUZZ
@given(depth=st.integers(1, 5000), kind=st.sampled_from([b"\x91", b"\x81\xa1k"]))
def test_codec_depth_bombs_are_refused_past_max_depth(depth: int, kind: bytes) -> None:
    frame = kind * depth + b"\xc0"
    if depth <= 32:  # max_depth is inclusive
        msgpack_numpy.unpackb(frame)
        return
    with pytest.raises(CodecError, match="deeper"):
        msgpack_numpy.unpackb(frame)


@settings(FUZZ, max_examples=max(10, EXAMPLES // 5))
@given(shape=st.lists(st.integers(1, 2**40), min_size=1, max_size=6), dtype=DTYPE_NAMES)
def test_codec_huge_declared_shapes_allocate_nothing(shape: list[int], dtype: str) -> None:
    frame = msgpack.packb({"obs": _ndarray_map(dtype, shape, b"\x00" * 16)})
    _assert_small_allocation(lambda: msgpack_numpy.unpackb(frame), CodecError, len(frame))


# --- geco.v1 gRPC tensors -------------------------------------------------------------------

INT64S = st.one_of(st.integers(-3, 8), st.sampled_from([2**31, 2**40, 2**62, 2**63 - 1, -(2**63)]))


@FUZZ
@example(dtype="float32", shape=[0, 2**62], data=b"")  # found by hand: numpy refused the shape
@given(
    dtype=st.one_of(st.sampled_from(sorted(grpc_policy.DTYPES)), st.text(max_size=8)),
    shape=st.lists(INT64S, max_size=40),
    data=st.binary(max_size=96),
)
def test_grpc_tensors_decode_or_refuse(dtype: str, shape: list[int], data: bytes) -> None:
    tensor = policy_pb2.Tensor(dtype=dtype, shape=shape, data=data)
    try:
        array = grpc_policy.decode_tensor("x", tensor)
    except InvalidRequest as exc:
        assert exc.key == "x"
        return
    assert array.shape == tuple(shape) and array.nbytes == len(data)
    assert not array.flags.writeable  # a view of the request's bytes, never scribbled on


@settings(FUZZ, max_examples=max(10, EXAMPLES // 5))
@given(shape=st.lists(st.integers(1, 2**20), min_size=1, max_size=8))
def test_grpc_huge_declared_shapes_allocate_nothing(shape: list[int]) -> None:
    tensor = policy_pb2.Tensor(dtype="float32", shape=shape, data=b"\x00" * 16)
    if math.prod(shape) * 4 == 16:
        return  # the one shape that fits
    _assert_small_allocation(lambda: grpc_policy.decode_tensor("x", tensor), InvalidRequest, 16)


# --- Open Inference Protocol tensors -------------------------------------------------------

DATATYPES = st.sampled_from([*oip_codec.DATATYPES, "FP8", "STRING", "fp32", ""])


@FUZZ
@given(datatype=DATATYPES, shape=SHAPES, data=st.binary(max_size=96))
def test_oip_raw_tensors_decode_or_refuse(datatype: str, shape: list[int], data: bytes) -> None:
    try:
        dims = oip_codec.check_shape("x", shape)
        array = oip_codec.decode_raw("x", datatype, dims, data)
    except InvalidRequest as exc:
        assert exc.key == "x"
        return
    assert array.shape == tuple(shape)
    if datatype != "BYTES":
        assert array.nbytes == len(data)


@FUZZ
@given(
    datatype=DATATYPES,
    shape=SHAPES,
    values=st.recursive(
        st.one_of(st.integers(-(2**70), 2**70), st.floats(), st.booleans(), st.text(max_size=3),
                  st.none()),
        lambda inner: st.lists(inner, max_size=4),
        max_leaves=24,
    ),
)  # fmt: skip
def test_oip_json_tensors_decode_or_refuse(datatype: str, shape: list[int], values: Any) -> None:
    try:
        dims = oip_codec.check_shape("x", shape)
        array = oip_codec.decode_list("x", datatype, dims, values)
    except InvalidRequest as exc:
        assert exc.key == "x"
        return
    assert array.shape == tuple(shape)


@settings(FUZZ, max_examples=max(10, EXAMPLES // 5))
@given(shape=st.lists(st.integers(1, 2**20), min_size=1, max_size=8), datatype=DATATYPES)
def test_oip_huge_declared_shapes_allocate_nothing(shape: list[int], datatype: str) -> None:
    data = b"\x01\x00\x00\x00a" * 4

    def decode() -> Any:
        return oip_codec.decode_raw("x", datatype, oip_codec.check_shape("x", shape), data)

    if math.prod(shape) * 5 <= len(data):
        return  # small enough to be real
    _assert_small_allocation(decode, InvalidRequest, len(data))


# --- the observation validator and the request splitter ------------------------------------


@pytest.fixture(scope="module")
def policy(tiny_checkpoint: Path) -> GeCOPolicy:
    return GeCOPolicy.from_checkpoint(tiny_checkpoint)


def _arrays() -> st.SearchStrategy[Any]:
    floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
    plain = st.builds(
        _cast,
        st.lists(floats, min_size=0, max_size=4),
        st.sampled_from([np.float32, np.float64, np.int64, np.uint8, np.complex64, bool]),
    )
    misaligned = st.binary(min_size=9, max_size=9).map(
        lambda b: np.frombuffer(b, dtype=np.float32, count=2, offset=1)  # unaligned view
    )
    strided = st.lists(st.floats(-5, 5), min_size=4, max_size=4).map(
        lambda v: np.asarray(v, np.float32)[::2]  # non-contiguous
    )
    odd = st.sampled_from(
        [np.zeros(2, dtype="f4,i4"), np.array([object(), 1], dtype=object),
         np.array(["1", "2"]), np.zeros((2, 1), np.float32), np.float32(1.0), np.zeros(0)]
    )  # fmt: skip
    lists = st.lists(st.one_of(floats.map(float), st.text(max_size=2), st.none()), max_size=3)
    return st.one_of(plain, misaligned, strided, odd, lists, st.text(max_size=5), st.none())


def _cast(values: list[float], dtype: Any) -> np.ndarray:
    with np.errstate(all="ignore"), __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("ignore")
        return np.array(values, dtype=np.float64).astype(dtype)


def _prompts() -> st.SearchStrategy[Any]:
    return st.one_of(
        st.text(max_size=40),
        st.text(min_size=2049, max_size=2100),
        st.binary(max_size=12),  # often not UTF-8
        st.sampled_from(["go to target 1", "\udcff", b"\xff\xfe", 3, None, ["a"]]),
    )


@FUZZ
@given(state=_arrays(), prompt=_prompts(), extra=st.dictionaries(
    st.sampled_from(["max_steps", "tolerance", "seed", "return_trace", "timeout", "bogus"]),
    st.one_of(st.integers(-5, 2**64), st.floats(), st.booleans(), st.text(max_size=3)),
    max_size=3,
))  # fmt: skip
def test_observation_validator_accepts_only_clean_requests(
    policy: GeCOPolicy, state: Any, prompt: Any, extra: dict[str, Any]
) -> None:
    payload = {STATE_KEY: state, PROMPT_KEY: prompt, **extra}
    try:
        request = split_request(payload, policy.cfg.observation, 128)
        params = request.parameters
        batch = policy.prepare([dict(request.observation)])
    except InvalidRequest as exc:
        assert exc.key is None or exc.key in payload
        return
    except ObservationError as exc:
        assert exc.key in (STATE_KEY, PROMPT_KEY)
        return
    assert params.max_steps is None or 1 <= params.max_steps <= 128
    state_tensor = batch[STATE_KEY]
    (feature,) = (f for f in policy.cfg.observation.features if f.key == STATE_KEY)
    assert state_tensor.shape == (1, *feature.shape)
    assert bool(state_tensor.isfinite().all())


# --- helpers ------------------------------------------------------------------------------


def _assert_small_allocation(decode: Any, error: type[Exception], payload_bytes: int) -> None:
    """``decode()`` either refuses with ``error`` or succeeds, allocating about the payload."""
    tracemalloc.start()
    try:
        decode()
    except error:
        pass
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < ALLOCATION_SLACK + 2 * payload_bytes, f"peak {peak} bytes"
