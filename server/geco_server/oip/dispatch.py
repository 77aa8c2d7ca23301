"""An Open Inference Protocol request's rows through the data plane, and model resolution.

With ``B > 1`` rows each row goes to the scheduler as its own request (so rows batch with other
clients'), row ``i`` with seed ``seed + i`` when a seed is given; a batch answers only when all
its rows have, with the first error if any row fails.
"""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from geco.policy import GeCOPolicy
from geco_server.oip.codec import PREV_ACTIONS
from geco_server.runtime.dataplane import InferRequest, InferResponse
from geco_server.runtime.errors import ModelNotFound
from geco_server.runtime.parameters import parse_parameters
from geco_server.runtime.service import InferenceService


def row_requests(
    rows: list[dict[str, Any]], params: Mapping[str, Any], max_steps_limit: int
) -> list[InferRequest]:
    """One typed request per row; the parameters are checked once, before any compute."""
    parameters = parse_parameters(params, max_steps_limit)
    requests = []
    for i, row in enumerate(rows):
        row_params = parameters
        if i and parameters.seed is not None:
            row_params = replace(parameters, seed=parameters.seed + i)
        observation = dict(row)
        prev = observation.pop(PREV_ACTIONS, None)
        if prev is not None:  # the warm-start input is a parameter of the data plane
            row_params = replace(row_params, prev_actions=np.asarray(prev, dtype=np.float32))
        requests.append(InferRequest(observation, row_params))
    return requests


async def infer_rows(
    service: InferenceService,
    model: str,
    requests: list[InferRequest],
    timeout_s: float | None,
) -> list[InferResponse]:
    """Every row through the data plane at once; the first error, if any row fails."""
    if len(requests) == 1:
        return [await service.infer(requests[0], model=model, timeout_s=timeout_s)]
    results = await asyncio.gather(
        *(service.infer(r, model=model, timeout_s=timeout_s) for r in requests),
        return_exceptions=True,
    )
    answered: list[InferResponse] = []
    for result in results:
        if isinstance(result, BaseException):
            raise result
        answered.append(result)
    return answered


def resolve_model(
    service: InferenceService, name: str | None, version: str | None
) -> tuple[str, GeCOPolicy]:
    chosen, policy = service.model(name or None)
    if version and version != str(policy.cfg.version):
        raise ModelNotFound(
            f"model {chosen!r} has no version {version!r}; it serves version {policy.cfg.version!r}"
        )
    return chosen, policy


def earliest(*timeouts: float | None) -> float | None:
    given = [t for t in timeouts if t is not None]
    return min(given) if given else None
