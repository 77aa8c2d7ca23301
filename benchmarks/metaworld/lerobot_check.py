"""LeRobot's own reader on a dataset folder: run in the side environment ``.venv-lerobot``
(``make lerobot-venv``; ``tests/fixtures/lerobot/requirements.txt``), not the project's.

    PYTHONPATH=client .venv-lerobot/bin/python -m benchmarks.metaworld.lerobot_check DATASET \
        [--frames N]

Opens DATASET with ``LeRobotDataset(repo_id, root=DATASET)`` (LeRobot 0.4.4), checks its
episode and frame counts and tasks against ``meta/info.json``, reads N frames spread over the
dataset through LeRobot (its video decoding included), and compares each with what
``geco_client.lerobot`` (this checkout's client/, on ``PYTHONPATH``) reads for the same row: vectors
exactly, camera frames within one grey level. Prints one JSON line; exit status 1 on a mismatch.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def _torchvision_without_c_ops() -> None:
    """As in tests/fixtures/lerobot/make_fixture.py: PyPI's torchvision is a CUDA build whose C
    ops do not load on the CPU torch; declaring two op schemas lets it import."""
    lib = torch.library.Library("torchvision", "DEF")
    for op in ("nms", "qnms"):
        lib.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _torchvision_without_c_ops.lib = lib  # type: ignore[attr-defined]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--frames", type=int, default=64, help="frames compared (spread)")
    args = parser.parse_args()
    _torchvision_without_c_ops()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from geco_client.lerobot.reader import LeRobotReader

    started = time.perf_counter()
    theirs = LeRobotDataset("local/check", root=args.dataset)
    opened = time.perf_counter() - started
    ours = LeRobotReader(args.dataset)
    info = ours.info
    problems = []
    if theirs.num_episodes != info.total_episodes or theirs.num_frames != info.total_frames:
        problems.append(f"LeRobot sees {theirs.num_episodes} episodes, {theirs.num_frames} frames")
    if list(theirs.meta.tasks.index) != ours.tasks:
        problems.append(f"tasks {list(theirs.meta.tasks.index)} != {ours.tasks}")
    index = ("timestamp", "frame_index", "episode_index", "index", "task_index")
    vectors = [k for k, f in info.features.items() if f.dtype == "float32" and k not in index]
    frames = ours.frames(vectors)
    cameras = {k: ours.camera(k, frames) for k in info.cameras()}
    picks = np.unique(np.linspace(0, theirs.num_frames - 1, args.frames).round().astype(int))
    worst = 0
    for i in picks:
        item = theirs[int(i)]
        if int(item["episode_index"]) != frames.episode_index[i]:
            problems.append(f"row {i}: episode {int(item['episode_index'])}")
        if item["task"] != ours.tasks[int(frames.task_index[i])]:
            problems.append(f"row {i}: task {item['task']!r}")
        for key in vectors:
            if not np.array_equal(item[key].numpy(), frames.columns[key][i]):
                problems.append(f"row {i}: {key} differs")
        for key, images in cameras.items():
            lerobot = (item[key].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
            worst = max(worst, int(np.abs(lerobot.astype(int) - images[i].astype(int)).max()))
    if worst > 1:
        problems.append(f"camera frames differ by up to {worst} grey levels")
    print(json.dumps({
        "dataset": str(args.dataset), "episodes": theirs.num_episodes,
        "frames": theirs.num_frames, "compared": len(picks), "cameras": list(cameras),
        "max_camera_difference": worst, "lerobot_open_seconds": round(opened, 3),
        "ok": not problems, "problems": problems[:10],
    }))  # fmt: skip
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
