"""Training rows of a dataset rendered every K steps: chunks start at rendered frames only.

``geco collect --render-every K`` renders the frame before every K-th action of a
demonstration and holds it in between (a dataset has a frame per step). Training on every
step would pair a chunk with a frame up to K − 1 steps old, which no evaluation call ever
sees (a planning call renders its own frame). :class:`RenderedSteps` is the dataset seen
through its rendered steps — ``len``, ``observations`` and ``chunks`` index those rows only;
chunks still take the K − 1 actions after each start, so no action is lost — with an optional
random shift of the images (DrQ's pad-and-crop, edge pixels repeated) and an optional JPEG
round trip of a share of them at a random quality (``jpeg``: the artefacts a robot sending
``image_encoding="jpeg"`` adds, so the policy learns to ignore them), both drawn from the
batch's indices so a training step stays a pure function of (seed, step).
Normalisation statistics (``actions``, ``state_arrays``) are those of every step.
"""

from __future__ import annotations

import torch
from torch import Tensor

from geco.data import EpisodeDataset


def rendered_every(dataset: EpisodeDataset) -> int:
    """K of a dataset collected with ``--render-every K`` (1: every step has its frame)."""
    every = dataset.meta.info.get("render_every") or 1
    if not isinstance(every, int) or every < 1:
        raise ValueError(f"{dataset.path}: render_every must be a positive integer, got {every}")
    return every


class RenderedSteps(EpisodeDataset):
    """``base``'s steps ``start, start + K, …`` of each episode as the rows to sample."""

    def __init__(
        self,
        base: EpisodeDataset,
        every: int | None = None,
        shift: int = 0,
        jpeg: tuple[int, int] | None = None,
        jpeg_share: float = 0.5,
    ) -> None:
        self.__dict__.update(base.__dict__)  # a view: the tensors are shared, not copied
        self.every = rendered_every(base) if every is None else every
        if self.every < 1 or shift < 0:
            raise ValueError(f"every must be ≥ 1 and shift ≥ 0, got {self.every}, {shift}")
        if jpeg is not None and not 1 <= jpeg[0] <= jpeg[1] <= 100:
            raise ValueError(f"JPEG qualities must be LO,HI with 1 ≤ LO ≤ HI ≤ 100, got {jpeg}")
        if not 0.0 <= jpeg_share <= 1.0:
            raise ValueError(f"jpeg_share must lie in [0, 1], got {jpeg_share}")
        self.shift, self.jpeg, self.jpeg_share = shift, jpeg, jpeg_share
        self.rows = torch.cat(
            [torch.arange(start, end, self.every) for start, end in base.episode_bounds()]
        )

    def __len__(self) -> int:
        return int(self.rows.numel())

    def chunks(self, index: Tensor, horizon: int) -> Tensor:
        return super().chunks(self.rows[index], horizon)

    def observations(self, index: Tensor) -> dict[str, Tensor]:
        raw = super().observations(self.rows[index])
        if self.shift or self.jpeg is not None:
            images = [f.key for f in self.spec.of_kind("image")]
            generator = torch.Generator().manual_seed(_seed_of(index))
            for key in images:
                if self.shift:
                    raw[key] = random_shift(raw[key], self.shift, generator)
                if self.jpeg is not None:
                    raw[key] = jpeg_artefacts(raw[key], self.jpeg, self.jpeg_share, generator)
        return raw


def random_shift(pixels: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """``[B, H, W, C]`` images each moved by up to ``pad`` pixels in x and y, edge repeated."""
    b, h, w, _ = pixels.shape
    dy, dx = torch.randint(-pad, pad + 1, (2, b, 1), generator=generator)
    rows = (torch.arange(h)[None] + dy).clamp_(0, h - 1)  # [B, H]
    cols = (torch.arange(w)[None] + dx).clamp_(0, w - 1)  # [B, W]
    batch = torch.arange(b)[:, None, None]
    return pixels[batch, rows[:, :, None], cols[:, None, :]]


def jpeg_artefacts(
    pixels: Tensor, qualities: tuple[int, int], share: float, generator: torch.Generator
) -> Tensor:
    """``[B, H, W, 3]`` uint8 images, a random ``share`` of them through a JPEG round trip
    (``geco.sim.camera.jpeg_roundtrip``, 4:2:0 as the client sends) at a quality drawn
    uniformly from ``qualities`` (LO, HI)."""
    from geco.sim.camera import jpeg_roundtrip

    b = pixels.shape[0]
    chosen = (torch.rand(b, generator=generator) < share).nonzero().flatten().tolist()
    quality = torch.randint(qualities[0], qualities[1] + 1, (b,), generator=generator).tolist()
    if not chosen:
        return pixels
    out = pixels.clone()
    frames = out.numpy()
    for i in chosen:
        frames[i] = jpeg_roundtrip(frames[i], quality[i])
    return out


def _seed_of(index: Tensor) -> int:
    """A seed that is a function of the batch's row indices (and their order)."""
    weights = torch.arange(1, index.numel() + 1, dtype=torch.int64)
    return int((index.to(torch.int64) * weights).sum()) % (2**63 - 1)
