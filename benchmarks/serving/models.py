"""The models the benchmark serves, each in a one-model repository folder of its own.

- ``state``: the bundled default ``models/geco-metaworld-mt10`` (39-D state + prompt).
- ``image``: the same field and sampler with three 224×224 RGB views added to its observation,
  built through the project's config/checkpoint code with **random initial weights** (no
  pretrained image model exists; latency does not depend on what the weights learned, only the
  NFE does, and every variant runs the same seeds, so it does the same work).
- ``rf``: the same backbone made time-conditioned (the rectified-flow baseline), random weights,
  for timing RF's fixed-step Euler sampling at its step count (section 4).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.serving.common import ROOT
from geco.checkpoint import load_config, save_checkpoint
from geco.config import GeCOConfig, ObservationFeature, ObservationSpec, replace
from geco.model import GeCOModel
from geco.policy import GeCOPolicy
from geco_server.runtime.repository import load_repository
from geco_server.runtime.warmup import neutral_observation

BUNDLED = ROOT / "models" / "geco-metaworld-mt10"
IMAGE_KEYS = ("observation/image", "observation/wrist_image", "observation/side_image")
IMAGE_SIZE = 224


def state_repository(root: Path, tree: Path | None = None) -> Path:
    """A repository holding only the bundled model (a symlink, nothing copied): this
    checkout's, or the copy in another checkout's ``tree`` (whose code may not read this
    checkout's config)."""
    bundled = BUNDLED if tree is None else tree / "models" / BUNDLED.name
    repo = root / ("state" if tree is None else f"state-{tree.name}")
    repo.mkdir(parents=True, exist_ok=True)
    link = repo / BUNDLED.name
    if not link.exists():
        link.symlink_to(bundled, target_is_directory=True)
    return repo


def image_config(base: GeCOConfig) -> GeCOConfig:
    views = tuple(
        ObservationFeature(key=k, kind="image", dtype="uint8", shape=(IMAGE_SIZE, IMAGE_SIZE, 3))
        for k in IMAGE_KEYS
    )
    features = views + base.observation.features
    spec = ObservationSpec(features=features, prompts=base.observation.prompts)
    return replace(base, name="geco-image-3cam", observation=spec, provenance={"init": "random"})


def image_repository(root: Path, seed: int = 0) -> Path:
    """A checkpoint with three camera views, randomly initialised under ``seed``."""
    repo = root / "image"
    cfg = image_config(load_config(BUNDLED))
    torch.manual_seed(seed)
    model = GeCOModel(cfg)
    # Clones: the shared image encoder's tensors appear under every view's key (as EMA copies do
    # in training), and safetensors refuses aliased tensors.
    weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
    save_checkpoint(repo / cfg.name, cfg, weights)
    return repo


def rf_model(seed: int = 0) -> tuple[GeCOConfig, GeCOModel]:
    """The bundled backbone with a time input: rectified flow's network, random weights."""
    base = load_config(BUNDLED)
    cfg = replace(
        base,
        name="rf-timing",
        network={"time_conditioning": True},
        objective={"kind": "rf", "warm_fraction": 0.0},
    )
    torch.manual_seed(seed)
    return cfg, GeCOModel(cfg).eval()


def observation(policy: GeCOPolicy) -> dict[str, Any]:
    """The neutral observation, with seeded random pixels in the camera views."""
    obs = neutral_observation(policy.cfg)
    rng = np.random.default_rng(0)
    for key in IMAGE_KEYS:
        if key in obs:
            shape = np.asarray(obs[key]).shape
            obs[key] = rng.integers(0, 256, size=shape, dtype=np.uint8)
    return obs


def served_policy(repo: Path, device: str) -> tuple[str, GeCOPolicy]:
    """The default model of ``repo`` as the server loads it: its name and policy."""
    loaded = load_repository(str(repo), device)
    return loaded.default, loaded.policies[loaded.default]
