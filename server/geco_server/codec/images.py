"""Encoded camera images: JPEG or PNG bytes in place of an image feature's raw uint8 array.

Every transport hands an image feature's value through unchanged (msgpack ``bin``, a base64
string in JSON, ``geco.v1``'s ``encoded_images``, an Open Inference Protocol ``BYTES``
element, a parquet image cell); :func:`decode_images`, which ``InferenceService.infer`` calls
for every request before validating it, turns each into exactly the array the model's spec
declares, or refuses it 400 / ``INVALID_ARGUMENT`` naming the key (a row of
:class:`ImageRefusal`): unknown format, not base64, too many bytes, truncated, corrupt, a
wrong size, a wrong channel count, an unsupported pixel format.

**Bombs.** Width, height and channels are read from the image's own header by
:func:`read_header` (PNG's IHDR; JPEG's frame header, after at most
:data:`MAX_JPEG_SEGMENTS` segments) and compared with the spec *before* anything is decoded, so
an image declaring 60000×60000 pixels costs a header read. JPEG is then decoded into a buffer
of exactly the spec's size (simplejpeg's ``buffer=``: a header that lied cannot make it
allocate more), PNG by Pillow after its own header agreed.

**Libraries** (``benchmarks/serving/image_decode.py`` measured simplejpeg, Pillow and OpenCV on
a 224×224×3 frame): simplejpeg (libjpeg-turbo) decodes JPEG about twice as fast as Pillow or
OpenCV; for PNG Pillow is within 15 % of OpenCV, without OpenCV's 60 MB wheel.

**Off the loop.** A request's images decode together in one call of the decode pool
(``offload.py``) when their declared pixels exceed ``OFFLOAD_BYTES`` (a 224×224 camera does),
within the server's budget of bytes in decode.
"""

from __future__ import annotations

import base64
import binascii
import enum
import io
import math
import struct
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from geco_server.codec.limits import max_encoded_bytes
from geco_server.codec.offload import Decoder
from geco_server.runtime.errors import InvalidRequest
from geco_server.runtime.metadata import IMAGE_ENCODINGS, ModelMetadata

__all__ = ["IMAGE_ENCODINGS", "ImageRefusal", "decode_image", "decode_images", "read_header"]

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: The IEND chunk (length 0, type, CRC) that ends every PNG.
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
JPEG_END = b"\xff\xd9"
#: JPEG markers read before the frame header (real files have about ten; this bounds the
#: Python loop a hostile header can make the server run).
MAX_JPEG_SEGMENTS = 64
#: JPEG frame (SOFn) markers: baseline, extended, progressive, lossless, arithmetic variants.
_SOF = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))
#: Markers without a length (TEM, RST0-7); SOI (D8) ends up here too when repeated.
_STANDALONE = frozenset((0x01, *range(0xD0, 0xD8)))
#: PNG colour types → (channels, Pillow mode of the decoded image).
_PNG_COLOUR = {0: (1, "L"), 2: (3, "RGB"), 3: (3, "RGB"), 4: (2, "LA"), 6: (4, "RGBA")}


class ImageRefusal(enum.Enum):
    """Every way an encoded image is refused (400 / INVALID_ARGUMENT, naming the key)."""

    UNKNOWN_FORMAT = "{size} bytes that are neither JPEG nor PNG (starting {head}); send JPEG or PNG bytes or the raw uint8 array"  # noqa: E501
    NOT_BASE64 = "a string that is not base64 ({detail}); a JSON image is base64 JPEG or PNG"
    TOO_LARGE = "{size} bytes of {fmt}, more than the {limit} an image of {shape} may take"
    TRUNCATED = "truncated {fmt} data: {detail}"
    CORRUPT = "corrupt {fmt} data: {detail}"
    WRONG_SIZE = "{fmt} of {width}x{height} pixels (width x height), the model takes {want_width}x{want_height}"  # noqa: E501
    WRONG_CHANNELS = "{fmt} with {channels} channel(s) ({what}), the model takes {want}"
    UNSUPPORTED = "{fmt} {detail}; send 8-bit grayscale or RGB images"

    def error(self, key: str, **fields: Any) -> InvalidRequest:
        return InvalidRequest(f"image {key!r}: {self.value.format(**fields)}", key)


@dataclass(frozen=True)
class Header:
    """What an image's header declares: format, width, height, channels."""

    fmt: str  # "JPEG" or "PNG"
    width: int
    height: int
    channels: int
    detail: str  # colour type / components, for messages


@dataclass(frozen=True)
class ImageSpec:
    """One image feature: its key and the (height, width, channels) it must decode to."""

    key: str
    shape: tuple[int, ...]

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    @property
    def channels(self) -> int:
        return self.shape[2] if len(self.shape) == 3 else 1

    @property
    def elements(self) -> int:
        return math.prod(self.shape)


# --- headers --------------------------------------------------------------------------------


def sniff(data: bytes) -> str | None:
    if data.startswith(JPEG_MAGIC):
        return "JPEG"
    if data.startswith(PNG_MAGIC):
        return "PNG"
    return None


def read_header(key: str, data: bytes) -> Header:
    """The header of JPEG or PNG ``data``; refused when it is neither, cut or malformed."""
    fmt = sniff(data)
    if fmt == "PNG":
        return _png_header(key, data)
    if fmt == "JPEG":
        return _jpeg_header(key, data)
    raise ImageRefusal.UNKNOWN_FORMAT.error(key, size=len(data), head=data[:4].hex() or "empty")


def _png_header(key: str, data: bytes) -> Header:
    if len(data) < 33:
        raise ImageRefusal.TRUNCATED.error(key, fmt="PNG", detail="the IHDR header is cut")
    length, kind = struct.unpack_from(">I4s", data, 8)
    if kind != b"IHDR" or length != 13:
        raise ImageRefusal.CORRUPT.error(key, fmt="PNG", detail="the first chunk is not IHDR")
    width, height, depth, colour = struct.unpack_from(">IIBB", data, 16)
    if colour not in _PNG_COLOUR:
        raise ImageRefusal.CORRUPT.error(key, fmt="PNG", detail=f"colour type {colour}")
    if depth != 8 and not (colour in (0, 3) and depth in (1, 2, 4)):
        raise ImageRefusal.UNSUPPORTED.error(key, fmt="PNG", detail=f"of bit depth {depth}")
    channels, mode = _PNG_COLOUR[colour]
    what = "palette" if colour == 3 else mode
    return Header("PNG", width, height, channels, what)


def _jpeg_header(key: str, data: bytes) -> Header:
    view = memoryview(data)
    pos = 2
    for _ in range(MAX_JPEG_SEGMENTS):  # markers (fill bytes and standalone ones included)
        if pos + 2 > len(view):
            raise ImageRefusal.TRUNCATED.error(key, fmt="JPEG", detail="no frame header")
        if view[pos] != 0xFF:
            raise ImageRefusal.CORRUPT.error(key, fmt="JPEG", detail=f"no marker at byte {pos}")
        marker = view[pos + 1]
        pos += 1 if marker == 0xFF else 2  # 0xFF: a fill byte before the marker
        if marker == 0xFF or marker in _STANDALONE:
            continue
        if marker in (0xD9, 0xDA):  # EOI, or SOS before any frame header
            raise ImageRefusal.CORRUPT.error(key, fmt="JPEG", detail="no frame header")
        if pos + 2 > len(view):
            raise ImageRefusal.TRUNCATED.error(key, fmt="JPEG", detail="a segment is cut")
        (length,) = struct.unpack_from(">H", view, pos)
        if length < 2:
            raise ImageRefusal.CORRUPT.error(key, fmt="JPEG", detail=f"segment length {length}")
        if marker in _SOF:
            return _jpeg_frame(key, view, pos)
        pos += length
    detail = f"more than {MAX_JPEG_SEGMENTS} markers before the frame header"
    raise ImageRefusal.CORRUPT.error(key, fmt="JPEG", detail=detail)


def _jpeg_frame(key: str, view: memoryview, pos: int) -> Header:
    """The frame header (SOFn) whose length field is at ``pos``."""
    if pos + 8 > len(view):
        raise ImageRefusal.TRUNCATED.error(key, fmt="JPEG", detail="the frame header is cut")
    precision, height, width, components = struct.unpack_from(">BHHB", view, pos + 2)
    if precision != 8:
        detail = f"of {precision}-bit precision"
        raise ImageRefusal.UNSUPPORTED.error(key, fmt="JPEG", detail=detail)
    if height == 0 or width == 0:
        detail = f"declaring {width}x{height} pixels"
        raise ImageRefusal.CORRUPT.error(key, fmt="JPEG", detail=detail)
    if components not in (1, 3):
        detail = f"with {components} colour components (CMYK or other)"
        raise ImageRefusal.UNSUPPORTED.error(key, fmt="JPEG", detail=detail)
    return Header("JPEG", width, height, components, "grayscale" if components == 1 else "colour")


def check_header(header: Header, spec: ImageSpec) -> None:
    """Refuse a header whose size or channels differ from the spec's (before any decode)."""
    if (header.width, header.height) != (spec.width, spec.height):
        raise ImageRefusal.WRONG_SIZE.error(
            spec.key,
            fmt=header.fmt,
            width=header.width,
            height=header.height,
            want_width=spec.width,
            want_height=spec.height,
        )
    if header.channels != spec.channels:
        raise ImageRefusal.WRONG_CHANNELS.error(
            spec.key,
            fmt=header.fmt,
            channels=header.channels,
            what=header.detail,
            want=spec.channels,
        )


# --- decoding -------------------------------------------------------------------------------


#: How base64 text of a JPEG or PNG begins (a JSON string that arrived as bytes: an Open
#: Inference Protocol ``BYTES`` element in JSON ``data``).
BASE64_HEADS = (b"/9j/", b"iVBORw0KGgo")


def as_bytes(key: str, value: Any) -> bytes:
    """An encoded value's bytes: ``bytes`` as they are, a ``str`` (or bytes of base64 text of
    a JPEG or PNG) as base64."""
    if isinstance(value, str) or bytes(value[:11]).startswith(BASE64_HEADS):
        try:
            return base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ImageRefusal.NOT_BASE64.error(key, detail=exc) from None
    return bytes(value)


def decode_image(spec: ImageSpec, value: Any) -> np.ndarray:
    """``value`` (JPEG/PNG bytes, or base64 text of them) as uint8 of exactly ``spec.shape``."""
    data = as_bytes(spec.key, value)
    limit = max_encoded_bytes(spec.elements)
    if len(data) > limit:
        raise ImageRefusal.TOO_LARGE.error(
            spec.key, size=len(data), fmt=sniff(data) or "data", limit=limit, shape=list(spec.shape)
        )
    header = read_header(spec.key, data)
    check_header(header, spec)
    if not data.endswith(JPEG_END if header.fmt == "JPEG" else PNG_END):
        end = "EOI marker" if header.fmt == "JPEG" else "IEND chunk"
        detail = f"{len(data)} bytes that do not end with its {end}"
        raise ImageRefusal.TRUNCATED.error(spec.key, fmt=header.fmt, detail=detail)
    image = _decode_jpeg(spec, data) if header.fmt == "JPEG" else _decode_png(spec, data)
    return image.reshape(spec.shape)


def _decode_jpeg(spec: ImageSpec, data: bytes) -> np.ndarray:
    import simplejpeg

    colorspace = "GRAY" if spec.channels == 1 else "RGB"
    out = np.empty((spec.height, spec.width, spec.channels), dtype=np.uint8)
    try:
        image = simplejpeg.decode_jpeg(data, colorspace=colorspace, buffer=out, strict=True)
    except ValueError as exc:
        message = str(exc)
        cut = "premature end" in message.lower()
        kind = ImageRefusal.TRUNCATED if cut else ImageRefusal.CORRUPT
        raise kind.error(spec.key, fmt="JPEG", detail=message) from None
    if image.shape != out.shape:  # the decoder saw another frame than the header read
        detail = f"decodes to {list(image.shape)}, its header says {list(out.shape)}"
        raise ImageRefusal.CORRUPT.error(spec.key, fmt="JPEG", detail=detail)
    return image


def _decode_png(spec: ImageSpec, data: bytes) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as im:
            if im.size != (spec.width, spec.height):  # Pillow read another header than ours
                detail = f"Pillow reads {im.size[0]}x{im.size[1]} pixels"
                raise ImageRefusal.CORRUPT.error(spec.key, fmt="PNG", detail=detail)
            im.load()
            mode = {1: "L", 2: "LA", 3: "RGB", 4: "RGBA"}[spec.channels]
            image = np.asarray(im if im.mode == mode else im.convert(mode))
    except (InvalidRequest, MemoryError):
        raise
    except Exception as exc:  # Pillow's errors are OSError, SyntaxError, ValueError, zlib …
        message = str(exc) or type(exc).__name__
        truncated = "truncated" in message.lower()
        kind = ImageRefusal.TRUNCATED if truncated else ImageRefusal.CORRUPT
        raise kind.error(spec.key, fmt="PNG", detail=message) from None
    if image.dtype != np.uint8 or image.shape[:2] != (spec.height, spec.width):
        detail = f"decodes to {image.dtype} {list(image.shape)}"
        raise ImageRefusal.CORRUPT.error(spec.key, fmt="PNG", detail=detail)
    return image


def is_encoded(value: Any) -> bool:
    """Whether an image feature's value is encoded (bytes, or base64 text), not an array."""
    return isinstance(value, bytes | bytearray | memoryview | str)


def decode_all(
    specs: Mapping[str, ImageSpec], observation: Mapping[str, Any], keys: Sequence[str]
) -> dict[str, Any]:
    """``observation`` with the images under ``keys`` decoded."""
    decoded = dict(observation)
    for key in keys:
        decoded[key] = decode_image(specs[key], observation[key])
    return decoded


# --- the data plane's hook ------------------------------------------------------------------


def image_specs(meta: ModelMetadata) -> dict[str, ImageSpec]:
    """The image features of a model (those an encoded image may stand for)."""
    return {
        f.key: ImageSpec(f.key, tuple(f.shape))
        for f in meta.observation
        if f.kind == "image" and len(f.shape) in (2, 3)
    }


async def decode_images(
    specs: Mapping[str, ImageSpec],
    decoder: Decoder,
    observation: Mapping[str, Any],
    connection: Hashable | None = None,
) -> Mapping[str, Any]:
    """``observation`` with every encoded image of ``specs`` decoded (the same object when
    none is): on the loop when their pixels are few, else in ``decoder``'s pool within its
    budget."""
    if not specs:
        return observation
    keys = [k for k in specs if k in observation and is_encoded(observation[k])]
    if not keys:
        return observation
    size = sum(specs[k].elements for k in keys)
    return await decoder.run(
        size,
        connection if connection is not None else object(),
        decode_all,
        specs,
        observation,
        keys,
    )
