"""The policy's camera, and JPEG round trips of its frames.

Rendering (shadow-free offscreen frames, the feature names) is the client's,
:mod:`geco_client.sim.camera`, so that ``geco-robot`` renders exactly what demonstrations and
evaluations here render; this module re-exports it and adds :func:`jpeg_roundtrip`, what a
frame goes through when a robot sends it as JPEG.
"""

from __future__ import annotations

import numpy as np

from geco_client.sim.camera import IMAGE_PREFIX, camera_of, image_key, offscreen, render

__all__ = ["IMAGE_PREFIX", "SUBSAMPLING", "camera_of", "image_key", "jpeg_roundtrip", "offscreen",
           "render"]  # fmt: skip

#: JPEG chroma subsampling → simplejpeg's ``colorsubsampling``.
SUBSAMPLING = {"4:4:4": "444", "4:2:2": "422", "4:2:0": "420"}


def jpeg_roundtrip(frame: np.ndarray, quality: int, subsampling: str = "4:2:0") -> np.ndarray:
    """``frame`` (uint8 ``[H, W, 3]``) encoded as JPEG at ``quality`` and decoded again, with
    the libraries the wire uses: simplejpeg (libjpeg-turbo) encodes as
    ``geco_client.connect(image_encoding="jpeg")`` does and decodes as the server does.
    ``subsampling`` of the chroma: ``4:2:0``, the client's, halves its resolution both ways."""
    import simplejpeg

    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must lie in [1, 100], got {quality}")
    if subsampling not in SUBSAMPLING:
        raise ValueError(f"subsampling must be one of {', '.join(SUBSAMPLING)}, got {subsampling}")
    data = simplejpeg.encode_jpeg(
        np.ascontiguousarray(frame), quality=int(quality), colorsubsampling=SUBSAMPLING[subsampling]
    )
    return np.asarray(simplejpeg.decode_jpeg(data, colorspace="RGB"), dtype=np.uint8)
