"""The encoded-image hook of the data plane (``ServedCodec.decode_images``) and what the other
codecs give encoded images: OIP ``BYTES`` inputs, limits, metadata. Decoding itself is fuzzed
in ``tests/security/test_fuzz_images.py`` and run end to end in
``tests/integration/test_encoded_images.py``."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import numpy as np
import pytest

from geco.config import ObservationFeature
from geco_client.images import encode_jpeg, encode_png
from geco_server.codec import images
from geco_server.codec.limits import MIN_ENCODED_BYTES, DecodeLimits, max_encoded_bytes
from geco_server.codec.offload import OFFLOAD_BYTES
from geco_server.codec.served import ServedCodec
from geco_server.oip import codec as oip
from geco_server.runtime.errors import InvalidRequest
from geco_server.runtime.metadata import (
    ActionSpec,
    FeatureSpec,
    ModelMetadata,
    OodSetup,
    Replanning,
    SamplerDefaults,
)
from geco_server.runtime.settings import ServerSettings

pytestmark = pytest.mark.timeout(30)


def metadata(name: str, *features: FeatureSpec) -> ModelMetadata:
    return ModelMetadata(
        model=name, name=name, version="1", objective="geco", network="mlp",
        observation=features, prompts=("go",), action=ActionSpec("actions", 8, 2, 4),
        sampler=SamplerDefaults(10, 0.1, (0.1,)), ood=OodSetup("score", None),
        replanning=Replanning("cold", 4, ()),
    )  # fmt: skip


STATE = FeatureSpec("observation/state", "state", "float32", (2,))
PROMPT = FeatureSpec("prompt", "prompt", "string", ())
EYES = metadata(
    "eyes", STATE, FeatureSpec("observation/image", "image", "uint8", (16, 16, 3)), PROMPT
)
BIG = FeatureSpec("big", "image", "uint8", (144, 160, 3))  # 69 120 bytes: over OFFLOAD_BYTES
SMALL = FeatureSpec("small", "image", "uint8", (8, 12, 3))


def _codec(*features: FeatureSpec) -> ServedCodec:
    """The codec state of a server serving one model, ``cams``, with ``features``."""
    return ServedCodec.build({"cams": metadata("cams", *features)}, ServerSettings())


def test_large_images_decode_in_the_pool_and_small_ones_on_the_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    assert 144 * 160 * 3 > OFFLOAD_BYTES > 8 * 12 * 3
    threads: list[str] = []
    real = images.decode_all

    def spy(*args: Any) -> dict[str, Any]:
        threads.append(threading.current_thread().name)
        return real(*args)

    monkeypatch.setattr(images, "decode_all", spy)
    codec = _codec(SMALL, BIG)
    small = np.full((8, 12, 3), 7, np.uint8)
    big = np.full((144, 160, 3), 9, np.uint8)

    async def run(obs: dict[str, Any]) -> Any:
        return await codec.decode_images("cams", obs)

    out = asyncio.run(run({"small": encode_png(small), "big": big}))
    assert np.array_equal(out["small"], small) and out["big"] is big
    out = asyncio.run(run({"small": small, "big": encode_png(big)}))
    assert np.array_equal(out["big"], big)
    assert threads[0] == threading.current_thread().name
    assert threads[1].startswith("geco-decode")
    raw = {"small": small, "big": big}
    assert asyncio.run(run(raw)) is raw  # nothing encoded: nothing done


def test_decoded_images_are_exactly_the_spec() -> None:
    spec = images.ImageSpec("cam", (8, 12, 3))
    frame = (np.arange(8 * 12 * 3) % 256).astype(np.uint8).reshape(8, 12, 3)
    assert np.array_equal(images.decode_image(spec, encode_png(frame)), frame)
    decoded = images.decode_image(spec, encode_jpeg(frame, 95))
    assert decoded.shape == (8, 12, 3) and decoded.dtype == np.uint8
    gray = images.ImageSpec("gray", (8, 12))
    assert images.decode_image(gray, encode_png(frame[..., 0])).shape == (8, 12)
    assert images.decode_image(gray, encode_jpeg(frame[..., 0])).shape == (8, 12)


def test_oip_takes_an_encoded_image_as_one_bytes_element_a_row() -> None:
    features = {"cam": ObservationFeature(key="cam", kind="image", dtype="uint8", shape=(8, 12, 3))}
    check = oip.check_input
    assert check(oip.InputHeader("cam", "BYTES", (2,)), features, "m") == 2
    assert check(oip.InputHeader("cam", "BYTES", (2, 1)), features, "m") == 2
    assert check(oip.InputHeader("cam", "BYTES", ()), features, "m") is None
    assert check(oip.InputHeader("cam", "UINT8", (1, 8, 12, 3)), features, "m") == 1
    with pytest.raises(InvalidRequest, match=r"expected UINT8 \(or BYTES, JPEG or PNG\)"):
        check(oip.InputHeader("cam", "FP32", (1, 8, 12, 3)), features, "m")
    with pytest.raises(InvalidRequest, match="shape"):
        check(oip.InputHeader("cam", "BYTES", (1, 8, 12, 3)), features, "m")


def test_limits_leave_room_for_encoded_images() -> None:
    eyes = DecodeLimits.for_model(EYES, ServerSettings(max_batch_size=4))
    pixels = 16 * 16 * 3
    # An OIP row may carry the camera's largest encoding (a BYTES length included).
    assert eyes.oip_binary_bytes >= 4 * (4 + max_encoded_bytes(pixels))
    # A scoring item may be as small as its smallest encoded image.
    raw_only = 1 + sum(len(f.key) for f in EYES.observation) + 3 + 2 + pixels + 1
    assert eyes.min_item_bytes == raw_only - pixels + MIN_ENCODED_BYTES


def test_metadata_lists_the_encodings_of_camera_models_only() -> None:
    assert EYES.wire()["image_encodings"] == ["raw", "jpeg", "png"]
    assert metadata("arm", STATE, PROMPT).wire()["image_encodings"] == []
