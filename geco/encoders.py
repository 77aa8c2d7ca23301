"""Observation encoders: state vectors, camera images and the prompt → condition tokens.

The prompt goes through a table of learned embeddings (``EncoderConfig.prompt_encoder =
"table"``: one row per known instruction, a null row, optionally a separate unknown row) or
the hashed n-gram encoder (``"hashed"``, ``geco.prompts``), which embeds any instruction.

Each observation feature becomes one token of width E, so the condition is ``[B, N, E]`` with
N the number of features, in the order the observation spec lists them. The condition is
computed once per planning call and reused by every optimisation step.
"""

from __future__ import annotations

from math import gcd

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from geco.config import EncoderConfig, GeCOConfig, ObservationFeature, ObservationSpec, replace
from geco.prompts import PAD_NGRAM, ngram_table

#: Index of the null prompt: dropped instructions map here, and unknown ones unless the table
#: has a separate unknown row (``EncoderConfig.unknown_prompt``); known ones are i + 1.
NULL_PROMPT = 0
#: The seed of the separate unknown-prompt row: drawn like ``nn.Embedding``'s init, N(0, 1).
UNKNOWN_ROW_SEED = 15
#: The state-dict key of the table encoder's separate unknown-prompt row ``[1, E]``.
UNKNOWN_ROW_KEY = "encoder.prompt.unknown"


class StateEncoder(nn.Module):
    """Standardised state ``[B, S]`` → token ``[B, E]``."""

    def __init__(self, state_dim: int, embed_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, embed_dim), nn.SiLU(), nn.Linear(embed_dim, embed_dim)
        )

    def forward(self, state: Tensor) -> Tensor:
        return self.net(state)


class ImageEncoder(nn.Module):
    """A small CNN trained from scratch: uint8 pixels ``[B, H, W, 3]`` → token ``[B, E]``."""

    def __init__(self, channels: tuple[int, ...], embed_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        previous = 3
        for width in channels:
            layers += [
                nn.Conv2d(previous, width, kernel_size=3, stride=2, padding=1),
                nn.GroupNorm(gcd(8, width), width),
                nn.SiLU(),
            ]
            previous = width
        self.features = nn.Sequential(*layers)
        self.project = nn.Linear(previous, embed_dim)

    def forward(self, pixels: Tensor) -> Tensor:
        """uint8 ``[B, H, W, 3]`` → token ``[B, E]``, scaling to [-1, 1] in one pass."""
        image = pixels.permute(0, 3, 1, 2).to(torch.float32)  # [B, 3, H, W]
        image.mul_(2.0 / 255.0).sub_(1.0)  # = (x / 255) * 2 - 1, in place on the fresh copy
        h = self.features(image)  # [B, C, H', W']
        return self.project(h.mean(dim=(2, 3)))  # global average pool → [B, E]


class PromptEncoder(nn.Module):
    """Learned embedding per known instruction, plus a null token (index 0).

    During training a prompt is replaced by null with probability ``dropout``, so the null token
    learns the prompt-marginal behaviour and an unknown instruction at inference maps to it
    instead of failing. With ``separate_unknown`` one more row, index ``num_prompts + 1``, is
    reserved for unknown instructions: a buffer, not a parameter, so training (which only sees
    indices ``0 … num_prompts``) never changes it — not even through weight decay.
    """

    def __init__(
        self, num_prompts: int, embed_dim: int, dropout: float, separate_unknown: bool = False
    ) -> None:
        super().__init__()
        self.embedding = nn.Embedding(num_prompts + 1, embed_dim)
        self.dropout = dropout
        self.unknown: Tensor | None
        self.register_buffer("unknown", unknown_row(embed_dim) if separate_unknown else None)

    def forward(self, index: Tensor, generator: torch.Generator | None = None) -> Tensor:
        if self.training and self.dropout > 0:
            drop = torch.rand(index.shape, generator=generator, device=index.device) < self.dropout
            index = torch.where(drop, torch.full_like(index, NULL_PROMPT), index)
        if self.unknown is None:
            return self.embedding(index)
        return F.embedding(index, torch.cat((self.embedding.weight, self.unknown)))


class HashedPromptEncoder(nn.Module):
    """Every instruction its own embedding: the mean of its hashed n-grams' embeddings
    (``geco.prompts``) through a small MLP. The null prompt — dropped in training, or a
    prompt with no n-grams — is a learned vector instead.

    Input: prompt indices ``[B]`` (0 null, ``i + 1`` the spec's prompt ``i``: the training
    data), looked up in a precomputed n-gram table, or n-gram ids ``[B, M]`` padded with 0
    (``ObservationPreparer`` at inference, where a new instruction has no index).
    """

    def __init__(self, prompts: tuple[str, ...], cfg: EncoderConfig) -> None:
        super().__init__()
        self.bag = nn.EmbeddingBag(
            cfg.hash_buckets + 1, cfg.embed_dim, mode="mean", padding_idx=PAD_NGRAM
        )
        self.project = nn.Sequential(
            nn.Linear(cfg.embed_dim, cfg.embed_dim),
            nn.SiLU(),
            nn.Linear(cfg.embed_dim, cfg.embed_dim),
        )
        self.null = nn.Parameter(torch.randn(cfg.embed_dim))
        self.dropout = cfg.prompt_dropout
        # A function of the config: rebuilt on load, so not in the state dict.
        self.table: Tensor
        self.register_buffer("table", torch.from_numpy(ngram_table(prompts, cfg)), persistent=False)

    def forward(self, prompt: Tensor, generator: torch.Generator | None = None) -> Tensor:
        ids = self.table[prompt] if prompt.dim() == 1 else prompt  # [B, M]
        null = (ids == PAD_NGRAM).all(dim=1)  # [B]
        if self.training and self.dropout > 0:
            drop = torch.rand(ids.shape[:1], generator=generator, device=ids.device)
            null = null | (drop < self.dropout)
        tokens = self.project(self.bag(ids))  # [B, E]
        return torch.where(null[:, None], self.null.to(tokens.dtype), tokens)


class ObservationEncoder(nn.Module):
    """Encodes a prepared observation batch into condition tokens ``[B, N, E]``.

    The batch maps each feature key to a tensor: states ``[B, S]`` float (already
    standardised), images ``[B, H, W, 3]`` uint8, the prompt ``[B]`` long indices (or, for the
    hashed prompt encoder, ``[B, M]`` n-gram ids).
    """

    def __init__(self, spec: ObservationSpec, cfg: EncoderConfig) -> None:
        super().__init__()
        self.spec = spec
        self.embed_dim = cfg.embed_dim
        self.states = nn.ModuleDict()
        self.images = nn.ModuleDict()
        self.prompt: PromptEncoder | HashedPromptEncoder | None = None
        image_keys = [f.key for f in spec.of_kind("image")]
        shared = ImageEncoder(cfg.image_channels, cfg.embed_dim) if image_keys else None
        for feature in spec.features:
            name = _module_name(feature)
            if feature.kind == "state":
                self.states[name] = StateEncoder(feature.shape[0], cfg.embed_dim)
            elif feature.kind == "image":
                if cfg.shared_image_encoder and shared is not None:
                    self.images[name] = shared
                else:
                    self.images[name] = ImageEncoder(cfg.image_channels, cfg.embed_dim)
            elif cfg.prompt_encoder == "hashed":
                self.prompt = HashedPromptEncoder(spec.prompts, cfg)
            else:
                self.prompt = PromptEncoder(
                    len(spec.prompts),
                    cfg.embed_dim,
                    cfg.prompt_dropout,
                    separate_unknown=cfg.unknown_prompt == "separate",
                )
        # A learned per-feature embedding tells a shared image encoder's views apart.
        self.feature_embedding = nn.Parameter(torch.zeros(len(spec.features), cfg.embed_dim))

    @property
    def num_tokens(self) -> int:
        return len(self.spec.features)

    def forward(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        tokens: dict[str, Tensor] = self._image_tokens(batch)
        for feature in self.spec.features:
            value = batch[feature.key]
            name = _module_name(feature)
            if feature.kind == "state":
                tokens[feature.key] = self.states[name](value)
            elif feature.kind == "prompt":
                assert self.prompt is not None  # the spec has a prompt feature
                tokens[feature.key] = self.prompt(value, generator)
        ordered = [tokens[f.key] for f in self.spec.features]
        return torch.stack(ordered, dim=1) + self.feature_embedding  # [B, N, E]

    def _image_tokens(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """One token per view; views sharing one CNN go through it as one batch of B × views
        (per-sample ops only, so the same tokens as one call per view, in fewer, larger ops)."""
        groups: dict[int, list[ObservationFeature]] = {}
        for feature in self.spec.of_kind("image"):
            groups.setdefault(id(self.images[_module_name(feature)]), []).append(feature)
        tokens: dict[str, Tensor] = {}
        for views in groups.values():
            encoder = self.images[_module_name(views[0])]
            pixels = [batch[f.key] for f in views]
            out = encoder(pixels[0] if len(views) == 1 else torch.cat(pixels))
            for feature, token in zip(views, out.chunk(len(views)), strict=True):
                tokens[feature.key] = token
        return tokens


def _module_name(feature: ObservationFeature) -> str:
    # ModuleDict keys may not contain dots; observation keys such as "observation/state" may.
    return feature.key.replace(".", "_")


def unknown_row(embed_dim: int) -> Tensor:
    """The separate unknown-prompt row ``[1, E]``: N(0, 1) like ``nn.Embedding``'s default
    init, from a fixed seed (the same row whether trained from scratch or converted)."""
    generator = torch.Generator().manual_seed(UNKNOWN_ROW_SEED)
    return torch.randn(1, embed_dim, generator=generator)


def to_separate_unknown(
    cfg: GeCOConfig, state_dict: dict[str, Tensor]
) -> tuple[GeCOConfig, dict[str, Tensor]]:
    """A ``unknown_prompt="null"`` table checkpoint as ``"separate"``: the config switched and
    the unknown-prompt row added (index ``len(prompts) + 1``); every other tensor is the same
    object, so known prompts and the null token embed exactly as in ``cfg``."""
    enc = cfg.encoder
    if enc.prompt_encoder != "table" or enc.unknown_prompt != "null":
        raise ValueError(
            "only a table encoder with unknown_prompt 'null' converts, got "
            f"prompt_encoder {enc.prompt_encoder!r}, unknown_prompt {enc.unknown_prompt!r}"
        )
    if not any(f.kind == "prompt" for f in cfg.observation.features):
        raise ValueError("the checkpoint has no prompt feature")
    table = state_dict["encoder.prompt.embedding.weight"]
    converted = dict(state_dict)
    converted[UNKNOWN_ROW_KEY] = unknown_row(table.shape[1]).to(table.dtype)
    return replace(cfg, encoder={"unknown_prompt": "separate"}), converted
