"""The policy behind one small interface, so evaluation runs on a local checkpoint or against
a policy server: ``make_planner`` takes a checkpoint folder or a server URL (``ws://``,
``grpc://``, ``http://``, … — anything ``geco_client.connect`` takes).

A planner answers a batch of planning calls with objects shaped like ``geco.policy.PolicyOutput``
(``actions``, ``nfe``, ``converged``, ``ood_score``, ``residual_norms``), one per observation.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

import geco_client


@dataclass(frozen=True)
class PlanParams:
    """Per-call parameters; ``None`` takes the policy's defaults."""

    seed: int
    max_steps: int | None = None  # K_max for GeCO, the Euler step count for rectified flow
    tolerance: float | None = None  # τ (GeCO only)
    prev_actions: np.ndarray | None = None  # [n, D] robot units: warm start (chunking.py)
    inference_delay: int = 0  # d: the reply's first d actions are prev_actions[:d]


class PlanOutput(Protocol):
    """Read-only: ``PolicyOutput`` and ``RemoteOutput`` are frozen dataclasses."""

    @property
    def actions(self) -> np.ndarray: ...  # [T_a, d_a] robot units
    @property
    def nfe(self) -> int: ...
    @property
    def converged(self) -> bool: ...
    @property
    def ood_score(self) -> float: ...
    @property
    def residual_norms(self) -> tuple[float, ...]: ...


@dataclass(frozen=True)
class PlannerInfo:
    name: str
    objective: str  # "geco" or "rf"
    horizon: int
    steps_per_call: int
    max_steps: int  # the default K_max (GeCO) or Euler step count (rf)
    tolerance: float
    #: The observation features, as the metadata lists them (key, kind, dtype, shape):
    #: what ``geco.sim.views`` renders and slices for this policy.
    features: tuple[dict[str, Any], ...] = ()


class Planner(Protocol):
    info: PlannerInfo

    def plan(
        self, observations: Sequence[Mapping[str, Any]], params: Sequence[PlanParams]
    ) -> Sequence[PlanOutput]: ...


class LocalPlanner:
    """A checkpoint in this process: one ``GeCOPolicy.infer`` call per batch. ``sampler``:
    changes to the checkpoint's sampler config (``geco.config.replace`` style), for
    experiments with settings a request cannot carry (e.g. the warm-start sub-config)."""

    def __init__(
        self, checkpoint: str, device: str = "cpu", sampler: Mapping[str, Any] | None = None
    ) -> None:
        from geco.config import replace
        from geco.policy import GeCOPolicy

        self.policy = GeCOPolicy.from_checkpoint(checkpoint, device)
        if sampler:
            self.policy.cfg = replace(self.policy.cfg, sampler=dict(sampler))
        cfg = self.policy.cfg
        self.info = PlannerInfo(
            name=cfg.name,
            objective=cfg.objective.kind,
            horizon=cfg.action.horizon,
            steps_per_call=cfg.action.steps_per_call,
            max_steps=self.policy.default_max_steps,
            tolerance=cfg.sampler.tolerance,
            features=tuple(f.model_dump() for f in cfg.observation.features),
        )

    def plan(
        self, observations: Sequence[Mapping[str, Any]], params: Sequence[PlanParams]
    ) -> Sequence[PlanOutput]:
        from geco.policy import PolicyRequest

        requests = [
            PolicyRequest(
                obs,
                max_steps=p.max_steps,
                tolerance=p.tolerance,
                seed=p.seed,
                prev_actions=p.prev_actions,
                inference_delay=p.inference_delay,
            )
            for obs, p in zip(observations, params, strict=True)
        ]
        return self.policy.infer(requests)


@dataclass(frozen=True)
class RemoteOutput:
    actions: np.ndarray
    nfe: int
    converged: bool
    ood_score: float
    ood: bool
    residual_norms: tuple[float, ...]
    warm_started: bool = False


class RemotePlanner:
    """A policy server, through the robot-side client: a batch's calls go out concurrently on
    ``connections`` connections, so the server batches them as it batches robots. The API key
    is ``api_key`` or the environment's ``GECO_API_KEY``."""

    def __init__(self, url: str, connections: int = 4, api_key: str | None = None) -> None:
        api_key = api_key or os.environ.get("GECO_API_KEY")
        if connections < 1:
            raise ValueError(f"connections must be >= 1, got {connections}")
        self.url = url
        self.policies = [geco_client.connect(url, api_key) for _ in range(connections)]
        self._pool = ThreadPoolExecutor(connections, thread_name_prefix="geco-planner")
        meta = self.policies[0].get_server_metadata()
        action, sampler = meta["action_spec"], meta["sampler"]
        self.info = PlannerInfo(
            name=str(meta["name"]),
            objective=str(meta["objective"]),
            horizon=int(action["horizon"]),
            steps_per_call=int(action["steps_per_call"]),
            max_steps=int(sampler["max_steps"]),
            tolerance=float(sampler["tolerance"]),
            features=tuple(dict(f) for f in meta.get("observation_spec", ())),
        )

    def plan(
        self, observations: Sequence[Mapping[str, Any]], params: Sequence[PlanParams]
    ) -> Sequence[PlanOutput]:
        n = len(self.policies)

        def one(lane: int) -> list[tuple[int, RemoteOutput]]:
            out = []
            for i in range(lane, len(observations), n):  # each lane owns one connection
                p = params[i]
                request = {**observations[i], "seed": p.seed, "return_trace": True}
                if p.max_steps is not None:
                    request["max_steps"] = p.max_steps
                if p.tolerance is not None:
                    request["tolerance"] = p.tolerance
                if p.prev_actions is not None:
                    request["prev_actions"] = np.asarray(p.prev_actions, dtype=np.float32)
                    request["inference_delay"] = p.inference_delay
                reply = self.policies[lane].infer(request)
                out.append((i, _output(reply)))
            return out

        results: dict[int, RemoteOutput] = {}
        for part in self._pool.map(one, range(min(n, len(observations)))):
            results.update(part)
        return [results[i] for i in range(len(observations))]

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        for policy in self.policies:
            policy.close()


def _output(reply: Mapping[str, Any]) -> RemoteOutput:
    return RemoteOutput(
        actions=reply["actions"],
        nfe=int(reply["nfe"]),
        converged=bool(reply["converged"]),
        ood_score=float(reply["ood_score"]),
        ood=bool(reply["ood"]),
        residual_norms=tuple(float(r) for r in reply["residual_norms"]),
        warm_started=bool(reply.get("warm_started", False)),
    )


@dataclass(frozen=True)
class PlannerSpec:
    """What a worker process needs to build its own planner (picklable)."""

    target: str  # a checkpoint folder, or a server URL (scheme://…)
    device: str = "cpu"
    sampler: str | None = None  # JSON: changes to a local checkpoint's sampler config


def make_planner(spec: PlannerSpec) -> Planner:
    if "://" in spec.target:
        if spec.sampler:
            raise ValueError("sampler changes apply to a local checkpoint, not to a server")
        return RemotePlanner(spec.target)
    sampler = json.loads(spec.sampler) if spec.sampler else None
    return LocalPlanner(spec.target, spec.device, sampler)
