"""Split a request into its observation and its per-request parameters, and check both.

A request is flat, as openpi's are: the observation keys the model declares, plus optional
parameters ``max_steps`` (K_max, 1 … the server's limit), ``tolerance`` (τ ≥ 0), ``seed``
(0 … 2⁶³−1), ``return_trace`` (bool), ``timeout`` (seconds > 0), and for a warm start
``prev_actions`` (float32 ``[n, action_dim]``, robot units) with ``inference_delay`` (d ≥ 0;
the model bounds both, see ``GeCOPolicy.check_warm_start``). Any other key is refused,
naming it and listing what the model takes — a typo must not be silently ignored.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from geco.config import ObservationSpec
from geco_client.wire import MAX_SEED, PARAMETER_KEYS
from geco_server.runtime.dataplane import InferParameters, InferRequest
from geco_server.runtime.errors import InvalidRequest


def split_request(payload: Any, spec: ObservationSpec, max_steps_limit: int) -> InferRequest:
    """A flat request map (WebSocket, HTTP) as the typed request of the data plane."""
    return RequestSplitter(spec, max_steps_limit)(payload)


class RequestSplitter:
    """``split_request`` for one model, its key sets worked out once (per session or route),
    not per request: ``splitter(payload) -> InferRequest``."""

    def __init__(self, spec: ObservationSpec, max_steps_limit: int) -> None:
        self.observation_keys = frozenset(f.key for f in spec.features)
        self.parameter_keys = frozenset(PARAMETER_KEYS)
        self.max_steps_limit = max_steps_limit

    def __call__(self, payload: Any) -> InferRequest:
        if not isinstance(payload, Mapping):
            kind = type(payload).__name__
            raise InvalidRequest(f"the request must be a map of keys, got {kind}")
        known, parameters = self.observation_keys, self.parameter_keys
        observation: dict[str, Any] = {}
        raw: dict[str, Any] = {}
        for key, value in payload.items():
            if not isinstance(key, str):
                raise InvalidRequest(f"request keys must be strings, got {key!r}")
            if key in known:
                observation[key] = value
            elif key in parameters:
                raw[key] = value
            else:
                expected = sorted(known) + list(PARAMETER_KEYS)
                message = f"unexpected key {key!r}; this model takes {expected}"
                raise InvalidRequest(message, key=key)
        return InferRequest(observation, parse_parameters(raw, self.max_steps_limit))


#: The parameters of a request that sets none (shared: the dataclass is frozen).
DEFAULTS = InferParameters()


def parse_parameters(raw: Mapping[str, Any], max_steps_limit: int) -> InferParameters:
    if not raw:
        return DEFAULTS
    return InferParameters(
        max_steps=_integer(raw, "max_steps", 1, max_steps_limit),
        tolerance=_number(raw, "tolerance", minimum=0.0, strict=False),
        seed=_integer(raw, "seed", 0, MAX_SEED),
        return_trace=_boolean(raw, "return_trace"),
        timeout=_number(raw, "timeout", minimum=0.0, strict=True),
        prev_actions=_actions(raw, "prev_actions"),
        inference_delay=_integer(raw, "inference_delay", 0, MAX_SEED) or 0,
    )


def _actions(raw: Mapping[str, Any], key: str) -> np.ndarray | None:
    """A float32 matrix (an array, or nested lists from JSON); its shape is the model's to check."""
    value = raw.get(key)
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise InvalidRequest(f"parameter {key!r} must be numbers, got dtype {value.dtype}", key)
        array = value.astype(np.float32)
    elif isinstance(value, list):
        try:
            array = np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError, OverflowError) as exc:
            message = f"parameter {key!r} must be a matrix of numbers: {exc}"
            raise InvalidRequest(message, key) from None
    else:
        raise InvalidRequest(
            f"parameter {key!r} must be a [n, action_dim] array, got {type(value).__name__}", key
        )
    if array.ndim != 2:
        raise InvalidRequest(
            f"parameter {key!r} must be a [n, action_dim] matrix, got shape {list(array.shape)}",
            key,
        )
    return array


def _scalar(value: Any) -> Any:
    if isinstance(value, np.ndarray) and value.shape == ():
        return value.item()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _integer(raw: Mapping[str, Any], key: str, low: int, high: int) -> int | None:
    value = _scalar(raw.get(key))
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidRequest(f"parameter {key!r} must be an integer, got {value!r}", key=key)
    if not low <= value <= high:
        raise InvalidRequest(f"parameter {key!r} must lie in [{low}, {high}], got {value}", key=key)
    return value


def _number(raw: Mapping[str, Any], key: str, minimum: float, strict: bool) -> float | None:
    value = _scalar(raw.get(key))
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidRequest(f"parameter {key!r} must be a finite number, got {value!r}", key=key)
    if value < minimum or (strict and value == minimum):
        bound = f"> {minimum}" if strict else f">= {minimum}"
        raise InvalidRequest(f"parameter {key!r} must be {bound}, got {value}", key=key)
    return float(value)


def _boolean(raw: Mapping[str, Any], key: str) -> bool:
    value = _scalar(raw.get(key, False))
    if not isinstance(value, bool):
        raise InvalidRequest(f"parameter {key!r} must be true or false, got {value!r}", key=key)
    return value
