"""Rollout videos: frames with a caption (task, step, NFE of the call) to a GIF or an MP4.

A ``.gif`` is written with Pillow; an ``.mp4`` needs ``imageio`` with its ``imageio-ffmpeg``
plugin (not part of the ``sim`` extra, which keeps to Pillow).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SUFFIXES = (".gif", ".mp4")


class VideoUnavailable(RuntimeError):
    """The encoder for the requested format is not installed."""


def check_target(path: Path) -> None:
    """Refuse an unknown suffix or a missing encoder before the rollout starts."""
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--render {path}: the file must end in {' or '.join(SUFFIXES)}")
    try:
        import PIL  # noqa: F401
    except ImportError as exc:
        raise VideoUnavailable("rendering needs Pillow: pip install 'geco-client[sim]'") from exc
    if path.suffix.lower() == ".mp4":
        try:
            import imageio.v2  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError as exc:
            raise VideoUnavailable(
                f"--render {path}: MP4 needs imageio and imageio-ffmpeg "
                "(pip install imageio imageio-ffmpeg); or write a .gif"
            ) from exc


def caption(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    """``frame`` with ``lines`` drawn in its top-left corner on a dark band."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    line_height = 12
    draw.rectangle((0, 0, image.width, 4 + line_height * len(lines)), fill=(0, 0, 0))
    for i, text in enumerate(lines):
        draw.text((4, 2 + line_height * i), text, fill=(255, 255, 255))
    return np.asarray(image)


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> Path:
    """Write ``frames`` (``[H, W, 3]`` uint8) to ``path`` (.gif or .mp4); returns the path."""
    if not frames:
        raise ValueError("no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mp4":
        import imageio.v2 as imageio

        writer = imageio.get_writer(path, fps=fps, macro_block_size=1)
        with writer:  # typed as the Writer it is (``__enter__`` is typed as its base class)
            for frame in frames:
                writer.append_data(frame)
        return path
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0
    )
    return path
