"""Property-based fuzzing of the image decoders (``geco_server.codec.images``), as
``test_fuzz_decoders.py`` fuzzes the others.

Every input must either decode to exactly the spec's uint8 shape or be refused with
``InvalidRequest`` naming the key; any other exception would reach a client as a 500. Inputs
are arbitrary bytes, valid JPEG/PNG files cut at any point, with bytes flipped, and with their
headers rewritten to lie (any width, height, channels or bit depth, up to 65535² or 2³²-1).
Declared sizes never drive allocation: ``tracemalloc`` bounds what the JPEG path allocates
(its output buffer is numpy's), and a child process's peak RSS bounds what decoding bombs
costs in all (Pillow's and libjpeg's own allocations included).

``GECO_FUZZ_EXAMPLES`` sets the examples per test (default 150).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geco_client.images import encode_jpeg, encode_png
from geco_server.codec.images import ImageSpec, decode_image, read_header
from geco_server.runtime.errors import InvalidRequest

pytestmark = pytest.mark.timeout(120)
EXAMPLES = int(os.environ.get("GECO_FUZZ_EXAMPLES", "150"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=os.environ.get("GECO_FUZZ_RANDOM") is None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SPEC = ImageSpec("cam", (24, 32, 3))
GRAY = ImageSpec("gray", (24, 32))
_rng = np.random.default_rng(0)
FRAME = np.clip(
    np.mgrid[0:24, 0:32][1][..., None] * 6 + _rng.integers(0, 20, (24, 32, 3)), 0, 255
).astype(np.uint8)
SAMPLES = {
    "png": encode_png(FRAME),
    "jpeg": encode_jpeg(FRAME, 90),
    "png gray": encode_png(FRAME[..., 0]),
    "jpeg gray": encode_jpeg(FRAME[..., 0], 75),
}
#: Bytes a decode may allocate beyond its input (the 2.3 KB output, Pillow's/numpy's headers).
ALLOCATION_SLACK = 256 * 1024


def _decode_or_refuse(spec: ImageSpec, data: bytes | str) -> None:
    try:
        image = decode_image(spec, data)
    except InvalidRequest as exc:
        assert exc.key == spec.key
        assert exc.message.startswith(f"image {spec.key!r}: ")
        return
    assert image.dtype == np.uint8 and image.shape == spec.shape


@FUZZ
@given(st.binary(max_size=600))
def test_arbitrary_bytes_decode_or_refuse(data: bytes) -> None:
    _decode_or_refuse(SPEC, data)


@FUZZ
@given(st.sampled_from(["\x89PNG\r\n\x1a\n", "\xff\xd8\xff"]), st.binary(max_size=300))
def test_magic_followed_by_garbage_is_refused(magic: str, tail: bytes) -> None:
    _decode_or_refuse(SPEC, magic.encode("latin-1") + tail)


@FUZZ
@given(st.text(max_size=80))
def test_arbitrary_strings_decode_or_refuse(text: str) -> None:
    _decode_or_refuse(SPEC, text)


@FUZZ
@given(sample=st.sampled_from(list(SAMPLES)), cut=st.integers(0, 4000))
def test_truncations_are_refused(sample: str, cut: int) -> None:
    data = SAMPLES[sample]
    spec = GRAY if "gray" in sample else SPEC
    if cut >= len(data):
        assert decode_image(spec, data).shape == spec.shape
        return
    with pytest.raises(InvalidRequest) as info:
        decode_image(spec, data[:cut])
    assert info.value.key == spec.key


@FUZZ
@given(
    sample=st.sampled_from(list(SAMPLES)),
    flips=st.lists(st.tuples(st.integers(0, 4000), st.integers(0, 255)), min_size=1, max_size=8),
)
def test_flipped_bytes_decode_or_refuse(sample: str, flips: list[tuple[int, int]]) -> None:
    data = bytearray(SAMPLES[sample])
    for offset, value in flips:
        data[offset % len(data)] = value
    _decode_or_refuse(GRAY if "gray" in sample else SPEC, bytes(data))


DIMENSIONS = st.one_of(
    st.integers(0, 70),
    st.sampled_from([24, 32, 65535, 2**31, 2**32 - 1]),
    st.integers(0, 2**32 - 1),
)


@FUZZ
@given(
    width=DIMENSIONS,
    height=DIMENSIONS,
    depth=st.sampled_from([1, 2, 4, 8, 16, 0, 255]),
    colour=st.sampled_from([0, 2, 3, 4, 6, 1, 7]),
)
def test_lying_png_headers_are_refused_before_allocation(
    width: int, height: int, depth: int, colour: int
) -> None:
    data = bytearray(SAMPLES["png"])
    data[16:26] = struct.pack(">IIBB", width, height, depth, colour)
    _assert_small_allocation(lambda: _decode_or_refuse(SPEC, bytes(data)), len(data))


@FUZZ
@given(
    width=st.integers(0, 65535),
    height=st.integers(0, 65535),
    components=st.integers(0, 255),
    precision=st.sampled_from([8, 12, 16, 0]),
)
def test_lying_jpeg_headers_are_refused_before_allocation(
    width: int, height: int, components: int, precision: int
) -> None:
    data = bytearray(SAMPLES["jpeg"])
    sof = data.index(b"\xff\xc0")
    struct.pack_into(">BHHB", data, sof + 4, precision, height, width, components)
    _assert_small_allocation(lambda: _decode_or_refuse(SPEC, bytes(data)), len(data))


@FUZZ
@given(
    segments=st.integers(0, 5000),
    length=st.integers(0, 70000),
    kind=st.sampled_from(["segments", "standalone", "fill"]),
)
def test_jpeg_marker_floods_are_bounded(segments: int, length: int, kind: str) -> None:
    unit = {
        "segments": b"\xff\xe1" + struct.pack(">H", min(length, 65535)),
        "standalone": b"\xff\xd0",  # RST0, no length
        "fill": b"\xff",
    }[kind]
    flood = b"\xff\xd8" + unit * segments + b"\xff\xd9"
    with pytest.raises(InvalidRequest) as info:
        read_header("cam", flood)
    if kind != "segments" and segments > 64:
        assert "more than 64 markers" in info.value.message


def _assert_small_allocation(decode: object, payload_bytes: int) -> None:
    tracemalloc.start()
    try:
        decode()  # type: ignore[operator]
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < ALLOCATION_SLACK + 4 * payload_bytes, f"peak {peak} bytes"


# --- the whole process's memory: bombs cost a header read --------------------------------

_BOMBS = r"""
import json, resource, struct, sys, zlib
import numpy as np
from geco_client.images import encode_png
from geco_server.codec.images import ImageSpec, decode_image
from geco_server.runtime.errors import InvalidRequest

def chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

def png(width, height, idat):
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")

spec = ImageSpec("cam", (144, 160, 3))
decode_image(spec, encode_png(np.zeros(spec.shape, np.uint8)))  # libraries loaded, warm
zeros = zlib.compress(b"\x00" * (64 << 20), 9)  # 64 MB of rows in ~64 KB
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
refused = []
for data in (png(60000, 60000, zeros), png(2**31, 2**31, zeros), png(160, 144, zeros),
             png(160, 144, zeros[: len(zeros) // 2])):
    try:
        decode_image(spec, data)
    except InvalidRequest as exc:
        refused.append(exc.message)
    else:
        refused.append(None)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"grown_kb": after - before, "refused": refused}))
"""


def test_bombs_cost_the_process_no_memory() -> None:
    done = subprocess.run(
        [sys.executable, "-c", _BOMBS], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert "PNG of 60000x60000 pixels" in out["refused"][0]
    assert "PNG of 2147483648x2147483648 pixels" in out["refused"][1]
    # 64 MB of zero rows in a stream within the byte limit: only the declared rows inflate.
    assert out["grown_kb"] < 16 * 1024, out
