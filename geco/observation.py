"""Validate raw observations against a model's spec and turn them into encoder tensors.

Accepts per observation a mapping of key → numpy array (or nested lists) for states and
images, and a ``str`` (or UTF-8 ``bytes``) for the prompt. Refuses with ``ObservationError``,
naming the key: a missing key, a wrong shape, a dtype that is not integer or float (bool,
object, complex, structured, strings where arrays belong), a state with NaN or Inf or too
large to normalise, image pixels that are floats or integers outside [0, 255], and a prompt
that is not a string, not UTF-8 or longer than ``MAX_PROMPT_CHARS``. With the table prompt
encoder a prompt becomes an index ``[B]``: a known one its own, one the model does not know the
null token's (or, with ``unknown_prompt="separate"``, the reserved last row's). With the hashed
encoder it becomes its n-gram ids ``[B, M]`` (``geco.prompts``), a new instruction included.

Only the keys the spec declares are read: this module ignores any other key. Refusing those is
the caller's choice — the server refuses them before they get here (a typo must not pass
silently); ``GeCOPolicy.infer`` in process does not.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from geco.config import EncoderConfig, ObservationFeature, ObservationSpec
from geco.encoders import NULL_PROMPT
from geco.errors import ObservationError
from geco.normalization import Normalizer
from geco.prompts import prompt_ngram_ids

MAX_PROMPT_CHARS = 2048


class ObservationPreparer:
    """``prepare(observations) -> {key: tensor [B, ...]}`` for ``GeCOModel.encode``.

    ``encoder``: the model's encoder config, which says how a prompt is read (the default,
    ``None``, is the default config: a table with unknown instructions on the null token).
    """

    def __init__(
        self, spec: ObservationSpec, normalizer: Normalizer, encoder: EncoderConfig | None = None
    ) -> None:
        self.spec = spec
        self.normalizer = normalizer
        self.encoder = encoder if encoder is not None else EncoderConfig()
        self.prompt_index = {p: i + 1 for i, p in enumerate(spec.prompts)}
        separate = self.encoder.unknown_prompt == "separate"
        self.unknown_prompt = len(spec.prompts) + 1 if separate else NULL_PROMPT
        self.hashed_prompt = self.encoder.prompt_encoder == "hashed"
        # The state statistics as float32 numpy: a server prepares requests on its event loop,
        # and each torch op there hands the GIL to the model's worker thread and waits for it
        # back. numpy's float32 ``(x - mean) / std`` rounds exactly as torch's does.
        self._state_stats = {
            key: (mean.numpy(), std.numpy()) for key, (mean, std) in normalizer.state.items()
        }

    def prepare(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, Tensor]:
        """Per key a CPU tensor ``[B, ...]``; no torch computation (numpy, then wrapped)."""
        if not observations:
            raise ValueError("no observations")
        batch: dict[str, Tensor] = {}
        for feature in self.spec.features:
            values = [self._value(obs, feature) for obs in observations]
            if feature.kind == "prompt":
                batch[feature.key] = torch.from_numpy(np.array(values, dtype=np.int64))  # [B(, M)]
            elif feature.kind == "state":
                mean, std = self._state_stats[feature.key]
                with np.errstate(over="ignore", invalid="ignore"):
                    normalized = (np.stack(values) - mean) / std
                # Finite but huge values (say 3e38) overflow once normalised (found by fuzzing).
                if not np.isfinite(normalized).all():
                    raise ObservationError(
                        feature.key, "values are too large for the model's normalisation"
                    )
                batch[feature.key] = torch.from_numpy(normalized)
            else:
                batch[feature.key] = torch.from_numpy(np.stack(values))
        return batch

    def prompt_id(self, prompt: str) -> int:
        """The table index: a known instruction its own; any other the null token's (or the
        separate unknown row's, ``len(prompts) + 1``, with ``unknown_prompt="separate"``)."""
        return self.prompt_index.get(prompt.strip(), self.unknown_prompt)

    def prompt_input(self, prompt: str) -> int | np.ndarray:
        """What the prompt encoder reads: the table index, or the hashed n-gram ids ``[M]``."""
        if self.hashed_prompt:
            cfg = self.encoder
            return prompt_ngram_ids(prompt, cfg.hash_buckets, cfg.prompt_max_ngrams)
        return self.prompt_id(prompt)

    def _value(self, obs: Mapping[str, Any], feature: ObservationFeature) -> Any:
        if feature.key not in obs:
            raise ObservationError(feature.key, f"missing (the model needs {_describe(feature)})")
        value = obs[feature.key]
        if feature.kind == "prompt":
            if isinstance(value, bytes):
                try:
                    value = value.decode("utf-8")
                except UnicodeDecodeError as exc:
                    raise ObservationError(feature.key, "prompt is not valid UTF-8") from exc
            if not isinstance(value, str):
                raise ObservationError(
                    feature.key, f"expected a string, got {type(value).__name__}"
                )
            if len(value) > MAX_PROMPT_CHARS:
                raise ObservationError(
                    feature.key, f"prompt has {len(value)} characters, at most {MAX_PROMPT_CHARS}"
                )
            return self.prompt_input(value)
        if isinstance(value, str | bytes):
            raise ObservationError(feature.key, f"expected {_describe(feature)}, got a string")
        try:
            array = np.asarray(value)
        except (ValueError, TypeError) as exc:  # ragged nested lists, unconvertible objects
            raise ObservationError(
                feature.key, f"expected {_describe(feature)}, got a ragged or mixed sequence"
            ) from exc
        if array.dtype.kind not in "iuf":
            raise ObservationError(
                feature.key, f"expected {_describe(feature)}, got dtype {array.dtype}"
            )
        if array.shape != feature.shape:
            raise ObservationError(
                feature.key, f"expected shape {list(feature.shape)}, got {list(array.shape)}"
            )
        if feature.kind == "state":
            array = array.astype(np.float32)
            if not np.isfinite(array).all():
                raise ObservationError(feature.key, "contains NaN or Inf")
            return array
        if array.dtype != np.uint8:
            if array.dtype.kind == "f" or array.min() < 0 or array.max() > 255:
                raise ObservationError(
                    feature.key, f"expected uint8 pixels in [0, 255], got dtype {array.dtype}"
                )
            array = array.astype(np.uint8)
        return np.ascontiguousarray(array)


def _describe(feature: ObservationFeature) -> str:
    if feature.kind == "prompt":
        return "a string prompt"
    return f"{feature.dtype} array of shape {list(feature.shape)}"
