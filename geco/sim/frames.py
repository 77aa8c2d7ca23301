"""Training rows of a dataset rendered every K steps: chunks start at rendered frames only.

``geco collect --render-every K`` renders the frame before every K-th action of a
demonstration and holds it in between (a dataset has a frame per step). Training on every
step would pair a chunk with a frame up to K − 1 steps old, which no evaluation call ever
sees (a planning call renders its own frame). :class:`RenderedSteps` is the dataset seen
through its rendered steps — ``len``, ``observations`` and ``chunks`` index those rows only;
chunks still take the K − 1 actions after each start, so no action is lost — with an optional
random shift of the images (DrQ's pad-and-crop, edge pixels repeated), drawn from the batch's
indices so a training step stays a pure function of (seed, step).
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

    def __init__(self, base: EpisodeDataset, every: int | None = None, shift: int = 0) -> None:
        self.__dict__.update(base.__dict__)  # a view: the tensors are shared, not copied
        self.every = rendered_every(base) if every is None else every
        if self.every < 1 or shift < 0:
            raise ValueError(f"every must be ≥ 1 and shift ≥ 0, got {self.every}, {shift}")
        self.shift = shift
        self.rows = torch.cat(
            [torch.arange(start, end, self.every) for start, end in base.episode_bounds()]
        )

    def __len__(self) -> int:
        return int(self.rows.numel())

    def chunks(self, index: Tensor, horizon: int) -> Tensor:
        return super().chunks(self.rows[index], horizon)

    def observations(self, index: Tensor) -> dict[str, Tensor]:
        raw = super().observations(self.rows[index])
        if self.shift:
            images = [f.key for f in self.spec.of_kind("image")]
            generator = torch.Generator().manual_seed(_seed_of(index))
            for key in images:
                raw[key] = random_shift(raw[key], self.shift, generator)
        return raw


def random_shift(pixels: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """``[B, H, W, C]`` images each moved by up to ``pad`` pixels in x and y, edge repeated."""
    b, h, w, _ = pixels.shape
    dy, dx = torch.randint(-pad, pad + 1, (2, b, 1), generator=generator)
    rows = (torch.arange(h)[None] + dy).clamp_(0, h - 1)  # [B, H]
    cols = (torch.arange(w)[None] + dx).clamp_(0, w - 1)  # [B, W]
    batch = torch.arange(b)[:, None, None]
    return pixels[batch, rows[:, :, None], cols[:, None, :]]


def _seed_of(index: Tensor) -> int:
    """A seed that is a function of the batch's row indices (and their order)."""
    weights = torch.arange(1, index.numel() + 1, dtype=torch.int64)
    return int((index.to(torch.int64) * weights).sum()) % (2**63 - 1)
