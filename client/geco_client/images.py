"""Camera frames encoded on the robot: JPEG or PNG bytes instead of the raw uint8 array.

    with geco_client.connect("ws://robot-server:8000", image_encoding="jpeg", quality=90) as p:
        p.infer({"observation/image": frame, ...})  # frame: uint8 [H, W, 3], sent as JPEG

Three 224×224 views are 450 KB a call raw and ~30 KB as JPEG: on a robot's WiFi that is most
of a call's time (``benchmarks/serving/wire.py``). The server decodes each to exactly its
model's declared shape (``image_encodings`` in the model's metadata says what it accepts).
PNG is lossless (the same actions as raw); JPEG is lossy, and its ``quality`` (1-100) trades
bytes for fidelity.

Needs the ``images`` extra (``pip install 'geco-client[images]'``: simplejpeg for JPEG, Pillow
for PNG), imported on first use.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from typing import Any

import numpy as np

from geco_client.errors import InvalidRequest

ENCODINGS = ("raw", "jpeg", "png")
DEFAULT_JPEG_QUALITY = 90
#: zlib level for PNG: 1 is several times faster than the default 6 and barely larger.
PNG_COMPRESS_LEVEL = 1


def _missing(what: str) -> ImportError:
    return ImportError(f"{what} encoding needs the images extra: pip install 'geco-client[images]'")


def encode_jpeg(image: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """A uint8 ``[H, W, 3]`` (or ``[H, W]`` / ``[H, W, 1]`` grayscale) image as JPEG bytes."""
    try:
        import simplejpeg
    except ImportError:
        raise _missing("JPEG") from None
    array = np.ascontiguousarray(image)
    if array.ndim == 2:
        array = array[..., None]
    gray = array.shape[-1] == 1
    return bytes(
        simplejpeg.encode_jpeg(
            array,
            quality=int(quality),
            colorspace="GRAY" if gray else "RGB",
            colorsubsampling="Gray" if gray else "420",
        )
    )


def encode_png(image: np.ndarray) -> bytes:
    """A uint8 ``[H, W]`` or ``[H, W, C]`` (C = 1, 2, 3, 4) image as PNG bytes (lossless)."""
    try:
        from PIL import Image
    except ImportError:
        raise _missing("PNG") from None
    array = np.ascontiguousarray(image)
    if array.ndim == 3 and array.shape[-1] == 1:
        array = array[..., 0]
    out = io.BytesIO()
    Image.fromarray(array).save(out, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return out.getvalue()


def encode_image(image: Any, encoding: str, quality: int = DEFAULT_JPEG_QUALITY) -> Any:
    """``image`` as ``encoding`` (``raw``: unchanged); only uint8 images are encoded."""
    if encoding == "raw":
        return image
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim not in (2, 3):
        raise InvalidRequest(
            f"only uint8 [H, W(, C)] images can be sent as {encoding}, got {array.dtype} "
            f"{list(array.shape)}"
        )
    return encode_jpeg(array, quality) if encoding == "jpeg" else encode_png(array)


class ImageEncoder:
    """Encodes a model's image features in each observation before it is sent.

    ``metadata``: the model's (the WebSocket metadata frame); its ``observation_spec`` names
    the image keys, its ``image_encodings`` what the server accepts.
    """

    def __init__(
        self, encoding: str, metadata: Mapping[str, Any], quality: int = DEFAULT_JPEG_QUALITY
    ) -> None:
        if encoding not in ENCODINGS:
            raise ValueError(f"image_encoding must be one of {ENCODINGS}, got {encoding!r}")
        if not 1 <= int(quality) <= 100:
            raise ValueError(f"quality must be in [1, 100], got {quality}")
        self.encoding, self.quality = encoding, int(quality)
        spec = metadata.get("observation_spec") or ()
        self.keys = tuple(f["key"] for f in spec if f.get("kind") == "image")
        accepted = metadata.get("image_encodings") or ["raw"]
        if self.keys and encoding not in accepted:
            raise InvalidRequest(
                f"the server's model takes images as {list(accepted)}, not {encoding!r}"
            )

    def __call__(self, obs: dict[str, Any]) -> dict[str, Any]:
        """``obs`` with its image features encoded (the same dict when nothing is)."""
        if self.encoding == "raw" or not self.keys:
            return obs
        out = dict(obs)
        for key in self.keys:
            value = out.get(key)
            if value is not None and not isinstance(value, bytes | str):
                out[key] = encode_image(value, self.encoding, self.quality)
        return out
