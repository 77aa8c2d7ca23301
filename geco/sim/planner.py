"""The policy behind one small interface, so evaluation can run on a local checkpoint or,
later, against a policy server (the client issue plugs a URL into ``make_planner``).

A planner answers a batch of planning calls with objects shaped like ``geco.policy.PolicyOutput``
(``actions``, ``nfe``, ``converged``, ``ood_score``, ``residual_norms``), one per observation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class PlanParams:
    """Per-call parameters; ``None`` takes the policy's defaults."""

    seed: int
    max_steps: int | None = None  # K_max for GeCO, the Euler step count for rectified flow
    tolerance: float | None = None  # τ (GeCO only)


class PlanOutput(Protocol):
    actions: np.ndarray  # [T_a, d_a] robot units
    nfe: int
    converged: bool
    ood_score: float
    residual_norms: tuple[float, ...]


@dataclass(frozen=True)
class PlannerInfo:
    name: str
    objective: str  # "geco" or "rf"
    horizon: int
    steps_per_call: int
    max_steps: int  # the default K_max (GeCO) or Euler step count (rf)
    tolerance: float


class Planner(Protocol):
    info: PlannerInfo

    def plan(
        self, observations: Sequence[Mapping[str, Any]], params: Sequence[PlanParams]
    ) -> Sequence[PlanOutput]: ...


class LocalPlanner:
    """A checkpoint in this process: one ``GeCOPolicy.infer`` call per batch."""

    def __init__(self, checkpoint: str, device: str = "cpu") -> None:
        from geco.policy import GeCOPolicy

        self.policy = GeCOPolicy.from_checkpoint(checkpoint, device)
        cfg = self.policy.cfg
        self.info = PlannerInfo(
            name=cfg.name,
            objective=cfg.objective.kind,
            horizon=cfg.action.horizon,
            steps_per_call=cfg.action.steps_per_call,
            max_steps=self.policy.default_max_steps,
            tolerance=cfg.sampler.tolerance,
        )

    def plan(
        self, observations: Sequence[Mapping[str, Any]], params: Sequence[PlanParams]
    ) -> Sequence[PlanOutput]:
        from geco.policy import InferenceRequest

        requests = [
            InferenceRequest(obs, max_steps=p.max_steps, tolerance=p.tolerance, seed=p.seed)
            for obs, p in zip(observations, params, strict=True)
        ]
        return self.policy.infer(requests)


@dataclass(frozen=True)
class PlannerSpec:
    """What a worker process needs to build its own planner (picklable)."""

    target: str  # a checkpoint folder (a server URL once the client issue lands)
    device: str = "cpu"


def make_planner(spec: PlannerSpec) -> Planner:
    if "://" in spec.target:
        raise ValueError(
            f"{spec.target}: evaluating against a policy server is not available yet; "
            "pass a checkpoint folder"
        )
    return LocalPlanner(spec.target, spec.device)
