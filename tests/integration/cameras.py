"""A two-camera model for the encoded-image tests, and camera-like frames to send it.

The model is the tiny toy checkpoint's state + prompt with two views added through the
project's config and checkpoint code, random weights (actions only need to be a deterministic
function of the pixels): ``SMALL`` is 24×32 (height ≠ width, so a swapped size is caught),
``BIG`` 144×160 (69 120 bytes raw: over ``OFFLOAD_BYTES``, so its decode runs in the pool).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from geco.checkpoint import load_config, save_checkpoint
from geco.config import ObservationFeature, ObservationSpec, replace
from geco.model import GeCOModel
from geco.toy import PROMPT_KEY, STATE_KEY, label_state

MODEL = "cams"
SMALL = "observation/image"
BIG = "observation/wrist_image"
SHAPES = {SMALL: (24, 32, 3), BIG: (144, 160, 3)}
#: JPEG at quality 90 moves these actions by at most this much (max |Δ|; they lie in about
#: [-1, 1]): the model's response to a mean pixel error of ~2 levels on smooth frames.
JPEG_ACTION_TOLERANCE = 0.05


def camera_repository(root: Path, checkpoint: Path) -> Path:
    """A repository holding the two-camera model as ``cams``."""
    base = load_config(checkpoint)
    views = tuple(
        ObservationFeature(key=k, kind="image", dtype="uint8", shape=s) for k, s in SHAPES.items()
    )
    spec = ObservationSpec(
        features=views + base.observation.features, prompts=base.observation.prompts
    )
    cfg = replace(
        base,
        name=MODEL,
        observation=spec,
        encoder={"image_channels": (4, 8), "shared_image_encoder": False},
    )
    torch.manual_seed(0)
    model = GeCOModel(cfg)
    weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
    repo = root / "cameras"
    save_checkpoint(repo / MODEL, cfg, weights)
    return repo


def frame(shape: tuple[int, ...], seed: int) -> np.ndarray:
    """A smooth camera-like uint8 frame (gradients and a bright square)."""
    rng = np.random.default_rng(seed)
    h, w, c = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([x / w, y / h, (x + y) / (w + h)][:c], axis=-1) * 180 + 30
    top, left = rng.integers(0, h // 2), rng.integers(0, w // 2)
    base[top : top + h // 3, left : left + w // 3] = rng.uniform(60, 250, size=c)
    return np.clip(base, 0, 255).astype(np.uint8)


def camera_observation(seed: int = 0) -> dict[str, Any]:
    """An observation of the two-camera model: state, prompt and both frames (raw)."""
    return {
        STATE_KEY: label_state(seed % 3, 3),
        PROMPT_KEY: f"go to target {seed % 3}",
        **{key: frame(shape, seed + i) for i, (key, shape) in enumerate(SHAPES.items())},
    }
