"""Prompt text → hashed n-gram ids, for the hashed prompt encoder (no torch: cheap to import).

The hashed prompt encoder (``EncoderConfig.prompt_encoder = "hashed"``) reads a prompt as the
ids of its n-grams: word unigrams, word bigrams and character 3-grams of the normalised text
(stripped, lower-cased, whitespace collapsed), each hashed with BLAKE2b — stable across
processes, machines and Python versions, unlike the salted built-in ``hash()`` — into
``1 … hash_buckets``. Id 0 is padding: a prompt's ids are cut at ``prompt_max_ngrams`` and
padded to it, so requests stack into one ``[B, M]`` batch. A prompt with no n-grams (the
empty string) is all padding, which the encoder reads as the null prompt.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from itertools import pairwise

import numpy as np

from geco.config import EncoderConfig

#: The n-gram id that pads a prompt's row (and fills the null prompt's row entirely).
PAD_NGRAM = 0


def normalize_prompt(text: str) -> str:
    """Strip, lower-case and collapse runs of whitespace to one space."""
    return " ".join(text.lower().split())


def prompt_ngrams(text: str) -> list[str]:
    """The n-grams of a prompt, in order: ``w:`` words, ``b:`` word bigrams, ``c:`` character
    3-grams of the normalised text framed by one space each side (so a one-letter word still
    has one)."""
    norm = normalize_prompt(text)
    if not norm:
        return []
    words = norm.split(" ")
    grams = [f"w:{w}" for w in words]
    grams += [f"b:{a} {b}" for a, b in pairwise(words)]
    framed = f" {norm} "
    grams += [f"c:{framed[i : i + 3]}" for i in range(len(framed) - 2)]
    return grams


def ngram_bucket(gram: str, buckets: int) -> int:
    """The stable id ``1 … buckets`` of one n-gram (BLAKE2b, 8-byte digest)."""
    digest = hashlib.blake2b(gram.encode("utf-8"), digest_size=8).digest()
    return 1 + int.from_bytes(digest, "little") % buckets


@lru_cache(maxsize=4096)
def _prompt_ids(text: str, buckets: int, width: int) -> tuple[int, ...]:
    ids = [ngram_bucket(g, buckets) for g in prompt_ngrams(text)[:width]]
    return tuple(ids + [PAD_NGRAM] * (width - len(ids)))


def prompt_ngram_ids(text: str, buckets: int, width: int) -> np.ndarray:
    """int64 ``[width]``: the prompt's n-gram ids, cut at ``width``, padded with 0."""
    return np.array(_prompt_ids(text, buckets, width), dtype=np.int64)


def ngram_table(prompts: tuple[str, ...], cfg: EncoderConfig) -> np.ndarray:
    """int64 ``[P + 1, M]``: row 0 the null prompt (all padding), row i + 1 ``prompts[i]`` —
    what turns the training data's prompt indices into the hashed encoder's input."""
    rows = [np.full(cfg.prompt_max_ngrams, PAD_NGRAM, dtype=np.int64)]
    rows += [prompt_ngram_ids(p, cfg.hash_buckets, cfg.prompt_max_ngrams) for p in prompts]
    return np.stack(rows)
