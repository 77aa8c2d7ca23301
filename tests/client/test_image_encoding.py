"""The robot-side image encoder (``geco_client.images``), without a server."""

from __future__ import annotations

import numpy as np
import pytest

from geco_client.errors import InvalidRequest
from geco_client.images import ImageEncoder, encode_image, encode_jpeg, encode_png

pytestmark = pytest.mark.timeout(30)
METADATA = {
    "observation_spec": [
        {"key": "cam", "kind": "image", "dtype": "uint8", "shape": [8, 12, 3]},
        {"key": "state", "kind": "state", "dtype": "float32", "shape": [2]},
    ],
    "image_encodings": ["raw", "jpeg", "png"],
}
FRAME = (np.arange(8 * 12 * 3) % 251).astype(np.uint8).reshape(8, 12, 3)


def test_only_the_image_features_are_encoded() -> None:
    state = np.zeros(2, np.float32)
    for encoding, magic in (("png", b"\x89PNG"), ("jpeg", b"\xff\xd8\xff")):
        out = ImageEncoder(encoding, METADATA, quality=80)({"cam": FRAME, "state": state})
        assert out["cam"].startswith(magic) and out["state"] is state
    obs = {"cam": FRAME}
    assert ImageEncoder("raw", METADATA)(obs) is obs
    assert ImageEncoder("jpeg", METADATA)({"cam": b"already"})["cam"] == b"already"


def test_png_is_lossless_and_jpeg_quality_trades_bytes() -> None:
    import io

    from PIL import Image

    assert np.array_equal(np.asarray(Image.open(io.BytesIO(encode_png(FRAME)))), FRAME)
    gray = FRAME[..., 0]
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(encode_png(gray)))), gray)
    assert len(encode_jpeg(FRAME, 30)) < len(encode_jpeg(FRAME, 95))
    assert encode_jpeg(gray).startswith(b"\xff\xd8\xff")


def test_bad_settings_and_images_are_refused() -> None:
    with pytest.raises(ValueError, match="image_encoding"):
        ImageEncoder("webp", METADATA)
    with pytest.raises(ValueError, match="quality"):
        ImageEncoder("jpeg", METADATA, quality=0)
    with pytest.raises(InvalidRequest, match="not 'jpeg'"):
        ImageEncoder("jpeg", {**METADATA, "image_encodings": ["raw"]})
    # A model without cameras takes any setting (there is nothing to encode).
    assert ImageEncoder("jpeg", {"observation_spec": [], "image_encodings": []}).keys == ()
    with pytest.raises(InvalidRequest, match="only uint8"):
        encode_image(FRAME.astype(np.float32), "png")
