"""A toy multimodal dataset: a label picks a pair of target points; demos hold one of them.

Label l ∈ {0, …, L−1} is observed as a 2-D state ``(cos θ_l, sin θ_l)`` (optionally also as a
prompt and a tiny image), and its two modes sit at ``±r·(−sin θ_l, cos θ_l)`` in action space.
A good policy lands on one mode or the other, never on the mean between them — where an
averaging (regression) policy would go. Small enough to train in seconds on a CPU.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geco.config import ObservationFeature
from geco.data import DatasetWriter

STATE_KEY = "observation/state"
IMAGE_KEY = "observation/image"
PROMPT_KEY = "prompt"
MODE_RADIUS = 0.8


def label_state(label: int, num_labels: int) -> np.ndarray:
    theta = 2 * np.pi * label / num_labels
    return np.array([np.cos(theta), np.sin(theta)], dtype=np.float32)


def label_modes(label: int, num_labels: int) -> np.ndarray:
    """The two action modes ``[2, 2]`` of a label."""
    c, s = label_state(label, num_labels)
    direction = np.array([-s, c], dtype=np.float32)
    return np.stack([MODE_RADIUS * direction, -MODE_RADIUS * direction])


def label_image(label: int, num_labels: int, size: int = 16) -> np.ndarray:
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[..., label % 3] = 40 + 200 * label // max(num_labels - 1, 1)
    return image


def make_toy_dataset(
    path: str | os.PathLike[str],
    episodes_per_label: int = 32,
    num_labels: int = 3,
    episode_length: int = 4,
    with_prompt: bool = False,
    with_image: bool = False,
    seed: int = 0,
) -> Path:
    rng = np.random.default_rng(seed)
    features = [ObservationFeature(key=STATE_KEY, kind="state", dtype="float32", shape=(2,))]
    if with_image:
        features.append(
            ObservationFeature(key=IMAGE_KEY, kind="image", dtype="uint8", shape=(16, 16, 3))
        )
    if with_prompt:
        features.append(ObservationFeature(key=PROMPT_KEY, kind="prompt", dtype="string", shape=()))
    writer = DatasetWriter(features, action_dim=2)
    for label in range(num_labels):
        modes = label_modes(label, num_labels)
        for _ in range(episodes_per_label):
            target = modes[rng.integers(2)] + rng.normal(0, 0.01, size=2).astype(np.float32)
            obs: dict[str, np.ndarray | str] = {
                STATE_KEY: np.repeat(label_state(label, num_labels)[None], episode_length, 0)
            }
            if with_image:
                obs[IMAGE_KEY] = np.repeat(label_image(label, num_labels)[None], episode_length, 0)
            if with_prompt:
                obs[PROMPT_KEY] = f"go to target {label}"
            writer.add_episode(obs, np.repeat(target[None], episode_length, 0))
    return writer.save(path, info={"source": "geco.toy", "num_labels": num_labels, "seed": seed})
