"""The typed data plane: what every transport hands ``InferenceService.infer`` and gets back.

A transport decodes its wire format into an :class:`InferRequest` (the observation keys the
model declares and its :class:`InferParameters`) and
renders the :class:`InferResponse` into its own reply. Adding a request field is one field on
``InferParameters`` plus its parsing in ``runtime/parameters.py``; adding a reply field is
one field here plus one line in each transport's encoder (``fields`` below covers WebSocket
and HTTP at once).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from geco.policy import PolicyRequest


@dataclass(frozen=True)
class InferParameters:
    """The per-request parameters beside the observation; None means the model's default.

    Parsed and range-checked from any transport by ``geco_server.runtime.parameters``.
    """

    max_steps: int | None = None
    tolerance: float | None = None
    seed: int | None = None
    return_trace: bool = False
    timeout: float | None = None  # seconds
    # Warm start: the robot's unexecuted actions, float32 [n, D] in robot units, and how many
    # of them execute while this call runs (checked against the model by the service).
    prev_actions: np.ndarray | None = None
    inference_delay: int = 0


@dataclass(frozen=True)
class InferRequest:
    """One planning call: the observation (keys as the model declares them) and parameters."""

    observation: Mapping[str, Any]
    parameters: InferParameters = field(default_factory=InferParameters)

    def policy_request(self) -> PolicyRequest:
        """The method's request for this call, what ``GeCOPolicy.plan`` takes."""
        from geco.policy import PolicyRequest  # the method (torch) only where a model runs

        params = self.parameters
        return PolicyRequest(
            self.observation,
            max_steps=params.max_steps,
            tolerance=params.tolerance,
            seed=params.seed,
            prev_actions=params.prev_actions,
            inference_delay=params.inference_delay,
        )


@dataclass(frozen=True)
class Timings:
    """Milliseconds: queued before compute, computing (the batch it ran in), in the server."""

    queue_ms: float
    compute_ms: float
    total_ms: float
    step_rows: int = 1  # rows of the compute step that finished it (batching)


@dataclass(frozen=True)
class InferResponse:
    """One answered call: ``actions`` float32 ``[H, D]`` in robot units."""

    model: str
    version: str
    actions: np.ndarray
    nfe: int
    converged: bool
    ood_score: float
    ood: bool
    seed: int
    timings: Timings
    residual_norms: tuple[float, ...] | None = None  # with ``return_trace`` only
    warm_started: bool = False  # the descent started from ``prev_actions``, not noise

    def fields(self, prev_total_ms: float | None = None) -> dict[str, Any]:
        """The reply as a map, for the map-shaped encodings (msgpack-numpy, JSON).

        ``prev_total_ms``: on a lock-step connection, the server time of the previous call
        (openpi's ``server_timing.prev_total_ms``).
        """
        server_timing: dict[str, float] = {
            "queue_ms": self.timings.queue_ms,
            "infer_ms": self.timings.total_ms,
        }
        if prev_total_ms is not None:
            server_timing["prev_total_ms"] = prev_total_ms
        reply: dict[str, Any] = {
            "actions": self.actions,
            "nfe": self.nfe,
            "ood_score": self.ood_score,
            "ood": self.ood,
            "converged": self.converged,
            "warm_started": self.warm_started,
            "model": self.model,
            "version": self.version,
            "seed": self.seed,
            "queue_ms": self.timings.queue_ms,
            "policy_timing": {"infer_ms": self.timings.compute_ms},
            "server_timing": server_timing,
        }
        if self.residual_norms is not None:
            reply["residual_norms"] = list(self.residual_norms)
        return reply
