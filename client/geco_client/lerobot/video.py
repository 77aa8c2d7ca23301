"""The mp4 files of a LeRobot dataset's cameras, decoded (and encoded) with PyAV."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from geco_client.lerobot.format import LeRobotFormatError

#: The codec LeRobot records with (AV1 through SVT-AV1), and a fallback.
CODECS = ("libsvtav1", "libaom-av1", "libx264")


def _av() -> Any:
    try:
        import av
    except ImportError as exc:
        raise ImportError("LeRobot video needs PyAV: pip install 'geco-client[lerobot]'") from exc
    return av


@contextlib.contextmanager
def _scheduling_kept() -> Iterator[None]:
    """Give the calling thread its scheduling policy back afterwards. SVT-AV1, run as root, puts
    the thread that opens an encoder into ``SCHED_FIFO`` at priority 99 and leaves it there:
    every thread and process it starts later would inherit that, and a busy one would then
    starve the machine (a robot's control loop, a server's event loop)."""
    if not hasattr(os, "sched_getscheduler"):  # not Linux
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            os.sched_setscheduler(0, policy, param)


def decode_video(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of ``path`` as uint8 RGB ``[F, H, W, 3]`` and its time in seconds ``[F]``,
    in presentation order."""
    av = _av()
    frames, times = [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(float(frame.pts * stream.time_base) if frame.pts is not None else 0.0)
    except (av.FFmpegError, IndexError, OSError) as exc:
        raise LeRobotFormatError(path, f"not a readable video ({exc})") from exc
    if not frames:
        raise LeRobotFormatError(path, "holds no video frames")
    order = np.argsort(np.array(times), kind="stable")
    return np.stack(frames)[order], np.array(times)[order]


def encode_video(
    path: str | os.PathLike[str], frames: np.ndarray, fps: int, codec: str | None = None
) -> str:
    """Write uint8 RGB ``frames [F, H, W, 3]`` as an mp4 at ``fps`` (yuv420p, every frame a
    presentation time of index / fps); returns the codec used (the first of ``CODECS`` that
    this PyAV has, unless ``codec`` names one). The calling thread keeps its scheduling
    policy (see ``_scheduling_kept``)."""
    av = _av()
    name = codec or next(c for c in CODECS if c in av.codecs_available)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    height, width = frames.shape[1:3]
    with _scheduling_kept(), av.open(str(path), "w") as container:
        stream = container.add_stream(name, rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.time_base = Fraction(1, fps)
        if name == "libsvtav1":
            stream.options = {"g": "2", "crf": "30", "preset": "12"}
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    return {"libsvtav1": "av1", "libaom-av1": "av1", "libx264": "h264"}.get(name, name)
