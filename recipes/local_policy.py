"""The served model called in process, as a robot's client sees it, and the loop wrappers the
episode calibration drives it with.

``LocalPolicy`` answers a ``geco_client`` policy's ``infer`` with ``GeCOPolicy.infer`` on one
request: the reply fields and the metadata map are the server's (``geco_server.runtime``), so
``OODWatchdog`` and ``ActionChunkBroker`` run on it unchanged. The wrappers sit between the
broker and the watchdog:

- ``FixedDelay``: every warm call holds a prefix of ``d`` actions (``inference_delay`` d), as a
  real-time loop whose calls take d control steps; deterministic, unlike a timed loop;
- ``PromptAs``: the robot sends another instruction than its task's (the scene-only shift);
- ``Recorder``: keeps each planning call's kind, score and prompt, for the calibration.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from geco.policy import GeCOPolicy, PolicyRequest
from geco_client.episode import Call
from geco_client.policy import BasePolicy

#: Request keys that are parameters, not observation features (as the server parses them).
PARAMETERS = ("seed", "max_steps", "tolerance", "prev_actions", "inference_delay")


class LocalPolicy(BasePolicy):
    """One checkpoint, called in process with the server's request and reply fields."""

    def __init__(self, path: str | Path, model: str | None = None) -> None:
        from geco_server.runtime.metadata import ModelMetadata

        self.policy = GeCOPolicy.from_checkpoint(path)
        self.metadata = ModelMetadata.of(model or Path(path).name, self.policy).wire()
        self.keys = tuple(f.key for f in self.policy.cfg.observation.features)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        prev = obs.get("prev_actions")
        request = PolicyRequest(
            {k: obs[k] for k in self.keys},
            max_steps=obs.get("max_steps"),
            tolerance=obs.get("tolerance"),
            seed=obs.get("seed"),
            prev_actions=None if prev is None else np.asarray(prev, dtype=np.float32),
            inference_delay=int(obs.get("inference_delay") or 0),
        )
        start = time.perf_counter()
        out = self.policy.infer([request])[0]
        took = 1000.0 * (time.perf_counter() - start)
        return {
            "actions": out.actions,
            "nfe": out.nfe,
            "ood_score": out.ood_score,
            "ood": out.ood,
            "converged": out.converged,
            "warm_started": out.warm_started,
            "seed": out.seed,
            "client_timing": {"round_trip_ms": took},
        }

    def get_server_metadata(self) -> dict[str, Any]:
        return self.metadata


class _Wrapper(BasePolicy):
    def __init__(self, policy: BasePolicy) -> None:
        self.policy = policy

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        return self.policy.infer(obs)

    def reset(self) -> None:
        self.policy.reset()

    def get_server_metadata(self) -> dict[str, Any]:
        return self.policy.get_server_metadata()

    def close(self) -> None:
        self.policy.close()


class FixedDelay(_Wrapper):
    """Warm calls sent with ``inference_delay`` d (at most the actions sent)."""

    def __init__(self, policy: BasePolicy, delay: int) -> None:
        if delay < 1:
            raise ValueError(f"delay must be ≥ 1, got {delay}")
        super().__init__(policy)
        self.delay = delay

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        prev = obs.get("prev_actions")
        if prev is not None and len(prev):
            obs = {**obs, "inference_delay": min(self.delay, len(prev))}
        return self.policy.infer(obs)


class PromptAs(_Wrapper):
    """Sends ``prompts[task prompt]`` instead of the task's own instruction."""

    def __init__(self, policy: BasePolicy, prompts: Mapping[str, str], key: str = "prompt"):
        super().__init__(policy)
        self.prompts, self.key = dict(prompts), key

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        sent = obs.get(self.key)
        if isinstance(sent, str) and sent in self.prompts:
            obs = {**obs, self.key: self.prompts[sent]}
        return self.policy.infer(obs)


class Recorder(_Wrapper):
    """Keeps the calls of the current episode (``calls``); wraps an ``OODWatchdog``, whose
    replies carry ``call_kind``."""

    def __init__(self, policy: BasePolicy, key: str = "prompt") -> None:
        super().__init__(policy)
        self.key = key
        self.calls: list[Call] = []

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        reply = self.policy.infer(obs)
        prompt = obs.get(self.key)
        self.calls.append(
            Call(
                float(reply["ood_score"]),
                str(reply["call_kind"]),
                prompt if isinstance(prompt, str) else None,
            )
        )
        return reply

    def reset(self) -> None:
        self.calls = []
        super().reset()
