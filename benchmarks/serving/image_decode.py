"""Image decode time of the candidate libraries: simplejpeg, Pillow, OpenCV (headless).

One 224×224×3 camera frame (a synthetic scene: gradients, shapes and sensor noise, so JPEG
and PNG see what a camera gives them, not white noise), encoded once as JPEG (quality 90) and
PNG, then decoded ``--repeats`` times by each library installed; prints the median and p90 per
decode in milliseconds and the encoded sizes. The server decodes with the fastest kept one
(``server/geco_server/codec/images.py``).

Usage: ``python -m benchmarks.serving.image_decode [--repeats N]``.
"""

from __future__ import annotations

import argparse
import io
import time
from collections.abc import Callable

import numpy as np

SIZE = 224


def scene(seed: int = 0, size: int = SIZE) -> np.ndarray:
    """A camera-like RGB frame: a lit table, a few objects, sensor noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    image = np.stack([0.5 + 0.3 * x, 0.4 + 0.2 * y, 0.3 + 0.2 * (1 - x) * y], axis=-1) * 255
    for _ in range(6):
        cy, cx, r = rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.9), rng.uniform(0.04, 0.15)
        disk = (y - cy) ** 2 + (x - cx) ** 2 < r**2
        image[disk] = rng.uniform(0, 255, size=3)
    image += rng.normal(0, 4, size=image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def _encoders() -> tuple[bytes, bytes]:
    from PIL import Image

    frame = scene()
    jpeg, png = io.BytesIO(), io.BytesIO()
    Image.fromarray(frame).save(jpeg, format="JPEG", quality=90)
    Image.fromarray(frame).save(png, format="PNG", compress_level=1)
    return jpeg.getvalue(), png.getvalue()


def _decoders() -> dict[str, dict[str, Callable[[bytes], np.ndarray]]]:
    found: dict[str, dict[str, Callable[[bytes], np.ndarray]]] = {}
    try:
        import simplejpeg

        found["simplejpeg"] = {"jpeg": lambda b: simplejpeg.decode_jpeg(b, colorspace="RGB")}
    except ImportError:
        pass
    try:
        from PIL import Image

        def pil(b: bytes) -> np.ndarray:
            with Image.open(io.BytesIO(b)) as im:
                return np.asarray(im.convert("RGB"))

        found["Pillow"] = {"jpeg": pil, "png": pil}
    except ImportError:
        pass
    try:
        import cv2

        cv2.setNumThreads(1)

        def opencv(b: bytes) -> np.ndarray:
            bgr = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

        found["OpenCV"] = {"jpeg": opencv, "png": opencv}
    except ImportError:
        pass
    return found


def _time(fn: Callable[[bytes], np.ndarray], data: bytes, repeats: int) -> tuple[float, float]:
    fn(data)  # warm
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn(data)
        times.append((time.perf_counter() - started) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 90))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300)
    args = parser.parse_args()
    jpeg, png = _encoders()
    raw = SIZE * SIZE * 3
    print(f"224x224x3 frame: raw {raw} B, JPEG q90 {len(jpeg)} B, PNG {len(png)} B")
    print(f"{'library':<12}{'format':<7}{'p50 ms':>9}{'p90 ms':>9}")
    for name, formats in _decoders().items():
        for fmt, data in (("jpeg", jpeg), ("png", png)):
            if fmt in formats:
                p50, p90 = _time(formats[fmt], data, args.repeats)
                print(f"{name:<12}{fmt:<7}{p50:>9.3f}{p90:>9.3f}")


if __name__ == "__main__":
    main()
